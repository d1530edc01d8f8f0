from dreamfill import signals


def test_order_and_timing_match_architecture():
    assert signals.OBSERVATIONS == ("theta_tilt", "theta_lift", "f_tilt", "f_lift", "v", "tau_pull")
    assert signals.ACTIONS == ("u_tilt", "u_lift", "u_throttle")
    assert signals.DT == 0.015
    assert abs(signals.AGENT_DT - 0.225) < 1e-12


def test_ranges_are_ordered():
    for s in signals.SIGNALS.values():
        assert s.low < s.high, s.name

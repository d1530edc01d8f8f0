import torch

from dreamfill.worldmodel import ModelConfig, WorldModel, count_parameters


def test_paper_preset_has_the_papers_parameter_count():
    assert count_parameters(WorldModel(ModelConfig(hidden_size=512, n_mixtures=3))) == 1_096_237


def test_step_matches_forward():
    torch.manual_seed(0)
    model = WorldModel(ModelConfig(hidden_size=16, n_mixtures=2))
    x = torch.randn(3, 7, 10)
    full, _ = model(x)
    state = model.initial_state(3)
    mus = []
    for t in range(7):
        mix, state = model.step(x[:, t], state)
        mus.append(mix.mu)
    assert torch.allclose(torch.stack(mus, 1), full.mu, atol=1e-6)


def test_fast_step_without_autograd_matches_forward_and_follows_weight_changes():
    torch.manual_seed(1)
    model = WorldModel(ModelConfig(hidden_size=32, n_mixtures=3))
    x = torch.randn(4, 9, 10)
    with torch.no_grad():
        full, (h_end, c_end) = model(x)
        state = model.initial_state(4)
        outs = []
        for t in range(9):
            mix, state = model.step(x[:, t], state)
            outs.append(mix)
        for field in ("pi_logits", "mu", "log_sigma"):
            stepped = torch.stack([getattr(m, field) for m in outs], 1)
            assert torch.allclose(stepped, getattr(full, field), atol=1e-5), field
        assert torch.allclose(state[0], h_end, atol=1e-6)
        assert torch.allclose(state[1], c_end, atol=1e-6)
        # Changing a weight in place (as an optimiser step does) must reach step().
        model.lstm.weight_hh_l0.mul_(0.5)
        again, _ = model(x)
        mix, _ = model.step(x[:, 0], model.initial_state(4))
        mix = model.step(x[:, 1], _)[0]
        assert torch.allclose(mix.mu, again.mu[:, 1], atol=1e-5)
        assert not torch.allclose(mix.mu, full.mu[:, 1], atol=1e-3)


def test_model_info_prints_the_papers_count():
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "dreamfill.cli", "model-info", "--preset", "paper"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert "trainable parameters: 1096237" in out.stdout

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

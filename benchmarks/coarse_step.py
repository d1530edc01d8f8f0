"""Would a world model that steps at the agent's 225 ms answer "what if" better? (issue 10)

Issue 10 lists "the model stepping at the 225 ms agent step with the 15 ms signals as input"
among the candidates. This probe trains one on a pipeline run's data and scores it with the
counterfactual benchmark (`dreamfill.dream.fidelity`: the same programs, pile states, field
runs and metrics as `eval-wm --counterfactual`), beside the run's own 15 ms world model.

The coarse model, per agent step b of a filling (blocks of ACTION_REPEAT samples):
- state s_b: the block's last sample and its mean (12 normalised values);
- input: s_{b-1}, the block's mean command (in the dream the program's, held), t / T_s;
- output: a diagonal Gaussian over the increment s_b − s_{b-1} (÷ its training std) and one
  over the filling's final mass (as the 15 ms model's m̂); an LSTM of `--hidden` units.
Training reads every filling on a block grid with a random offset per epoch; the last block
is padded with the last sample, so that the exit is in the data. The dream primes on the
operator's first 10 % (the grid ends where the priming does) and ends by the cycle's rules on
the samples interpolated linearly between block ends: exit tilt (filled), no progress for
2 s (stuck), 22.5 s (truncated).

    python benchmarks/coarse_step.py --run RUN [--hidden 64] [--epochs 60] [--json FILE]

RUN is a `dreamfill pipeline` directory (its data/ and models/world_model). A probe, not a
product: what it finds decides whether the world model and dream should get this form.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import polars as pl
import torch
from torch import nn
from tqdm import tqdm

from dreamfill.cycle import LOAD_STEPS_MAX, STUCK_STEPS, progress_step, reached_exit
from dreamfill.dataset import Normalizer, Sequences, filter_fills, split_fills
from dreamfill.dream.fidelity import (
    CounterfactualConfig,
    _loading,
    _operator_runs,
    compare,
    make_programs,
    priming_from_records,
    run_dream,
    run_field,
    spearman,
)
from dreamfill.errors import ConfigError
from dreamfill.logs.fills import read_fills
from dreamfill.savedmodel import write_text_atomic
from dreamfill.signals import ACTION_REPEAT, DT, OBSERVATIONS, T_LOAD_MAX, prime_length
from dreamfill.worldmodel.checkpoint import load_ensemble
from dreamfill.worldmodel.evaluate import WARMUP
from dreamfill.worldmodel.train import combine_fills

B = ACTION_REPEAT
N_OBS = len(OBSERVATIONS)
N_STATE = 2 * N_OBS
TILT, LIFT, V = (OBSERVATIONS.index(s) for s in ("theta_tilt", "theta_lift", "v"))


def block_states(x: np.ndarray, a: np.ndarray, offset: int) -> tuple[np.ndarray, np.ndarray]:
    """States [nb, 12] (last sample, mean) and mean commands [nb, 3] of the blocks of B
    samples from `offset` on (normalised x [n, 6], a [n, 3]); the last block padded with the
    last sample."""
    x, a = x[offset:], a[offset:]
    nb = -(-len(x) // B)
    pad = nb * B - len(x)
    x = np.concatenate([x, np.repeat(x[-1:], pad, 0)]).reshape(nb, B, N_OBS)
    a = np.concatenate([a, np.repeat(a[-1:], pad, 0)]).reshape(nb, B, 3)
    return np.concatenate([x[:, -1], x.mean(1)], 1), a.mean(1)


class Coarse(nn.Module):
    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.lstm = nn.LSTM(N_STATE + 3 + 1, hidden, batch_first=True)
        self.head = nn.Linear(hidden, 2 * N_STATE + 2)

    def forward(self, inputs, hc=None):
        out, hc = self.lstm(inputs, hc)
        y = self.head(out)
        mu, ls = y[..., : N_STATE + 1], y[..., N_STATE + 1 :].clamp(-7.0, 2.0)
        return mu, ls, hc


class Data:
    """Normalised fillings (x [n, 6], a [n, 3], final mass), in `dataset.Sequences`' order."""

    def __init__(self, fills: pl.DataFrame, norm: Normalizer) -> None:
        seqs = Sequences(fills, norm, keep_raw=False)
        self.norm, self.fill_ids = norm, seqs.fill_ids
        cuts = zip(seqs.offsets[:-1], seqs.offsets[1:], strict=True)
        inputs = [seqs.inputs[a:b].numpy() for a, b in cuts]
        self.x = [inp[:, :N_OBS] for inp in inputs]
        self.a = [inp[:, N_OBS : N_OBS + 3] for inp in inputs]
        self.m = seqs.m.tolist()

    def sequences(self, idx, offsets):
        """Padded (inputs [N, L, 16], targets [N, L, 13], mask [N, L]) for fillings idx."""
        rows = []
        for i, o in zip(idx, offsets, strict=True):
            o = min(int(o), len(self.x[i]) - 2)
            s, c = block_states(self.x[i], self.a[i], o)
            tb = (o + B * np.arange(len(s)) + B - 1) * DT / T_LOAD_MAX  # end of each block
            inp = np.concatenate([s[:-1], c[1:], tb[:-1, None]], 1)
            tgt = np.concatenate([s[1:] - s[:-1], np.full((len(s) - 1, 1), self.m[i])], 1)
            rows.append((inp, tgt))
        length = max(len(r[0]) for r in rows)
        inputs = np.zeros((len(rows), length, N_STATE + 4), np.float32)
        targets = np.zeros((len(rows), length, N_STATE + 1), np.float32)
        mask = np.zeros((len(rows), length), np.float32)
        for k, (inp, tgt) in enumerate(rows):
            inputs[k, : len(inp)], targets[k, : len(tgt)], mask[k, : len(inp)] = inp, tgt, 1
        return torch.from_numpy(inputs), torch.from_numpy(targets), torch.from_numpy(mask)


def train(data: Data, train_idx, test_idx, hidden: int, epochs: int, seed: int):
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    # the increments' scale, on the training fillings at offset 0
    _, tgt, mask = data.sequences(train_idx, np.zeros(len(train_idx), int))
    inc = tgt[..., :N_STATE][mask > 0]
    scale = torch.cat([inc.std(0).clamp_min(1e-3), torch.ones(1)])
    model = Coarse(hidden)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    test_seq = data.sequences(test_idx, [prime_length(len(data.x[i])) % B for i in test_idx])

    def nll(seq):
        inputs, targets, m = seq
        mu, ls, _ = model(inputs)
        z = (targets / scale - mu) / ls.exp()
        per = 0.5 * z.square() + ls
        return (per.sum(-1) * m).sum() / m.sum()

    best, best_state, bad, done = np.inf, None, 0, 0
    for epoch in (bar := tqdm(range(epochs), desc="coarse model", mininterval=2)):
        order = rng.permutation(train_idx)
        model.train()
        for batch in np.array_split(order, max(1, len(order) // 32)):
            seq = data.sequences(batch, rng.integers(0, B, len(batch)))
            loss = nll(seq)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
        model.eval()
        with torch.no_grad():
            test = float(nll(test_seq))
        bar.set_postfix(test_nll=f"{test:.3f}")
        done = epoch + 1
        if test < best:
            best, bad = test, 0
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
        else:
            bad += 1
            if bad >= 8:
                break
    model.load_state_dict(best_state)
    return model.eval(), scale, {"test_nll": best, "epochs": done}


@torch.no_grad()
def coarse_dream(model, scale, norm: Normalizer, records, programs, kappa, repeats, seed):
    """`fidelity.run_dream`'s results for the coarse model ([P, S] arrays)."""
    n_p, n_s = len(programs), len(records)
    gen = torch.Generator().manual_seed(seed)
    # priming: the operator's first 10 % of each pile state's loading, on the dream's grid
    primes = []
    for rec in records:
        load = _loading(rec)
        obs, act = rec.obs[load], rec.act[load]
        p = prime_length(len(obs))
        inp = norm.inputs(*(torch.from_numpy(np.asarray(v[:p], np.float32)) for v in (obs, act)),
                          torch.arange(p) * DT).numpy()  # fmt: skip
        o = p % B
        if p - o < 2 * B:
            raise ConfigError(f"coarse dream: the operator's filling on pile {rec.pile_id} "
                              f"primes {p} samples, under two blocks of {B}; use another seed")
        s, c = block_states(inp[:, :N_OBS], inp[:, N_OBS : N_OBS + 3], o)
        tb = (o + B * np.arange(len(s)) + B - 1) * DT / T_LOAD_MAX
        # the progress markers after the true primed samples
        marks = [np.float64(obs[0, LIFT]), np.float64(obs[0, TILT]), 0.0, 0.0]
        since = 0
        for j in range(1, p):
            moved, *marks = progress_step(*marks, obs[j, LIFT], obs[j, TILT], obs[j, V])
            since = 0 if moved else since + 1
        primes.append((np.concatenate([s[:-1], c[1:], tb[:-1, None]], 1), s[-1], p, marks,
                       since))  # fmt: skip
    n = n_p * n_s * repeats
    state_idx = np.tile(np.arange(n_s), n_p * repeats)
    prog = np.tile(np.repeat(np.arange(n_p), n_s), repeats)
    # prime each pile state once, then copy the LSTM state to its dreams
    h, c = [], []
    for inp, *_ in primes:
        _, _, (hh, cc) = model(torch.from_numpy(inp[None].astype(np.float32)))
        h.append(hh)
        c.append(cc)
    hc = (torch.cat(h, 1)[:, state_idx].contiguous(), torch.cat(c, 1)[:, state_idx].contiguous())
    s = torch.from_numpy(np.stack([primes[i][1] for i in state_idx]).astype(np.float32))
    k = np.array([primes[i][2] for i in state_idx])  # samples so far (the next one's index)
    marks = [np.array([primes[i][3][j] for i in state_idx]) for j in range(4)]
    since = np.array([primes[i][4] for i in state_idx])
    act_mean, act_std = (np.array(v) for v in (norm.act_mean, norm.act_std))
    obs_mean, obs_std = (np.array(v) for v in (norm.obs_mean, norm.obs_std))
    ended = np.zeros(n, bool)
    filled = np.zeros(n, bool)
    mass, tload = np.zeros(n), np.full(n, T_LOAD_MAX)
    m_hat = np.zeros(n)
    for step in range(programs.shape[1]):
        cmd = (programs[prog, step] - act_mean) / act_std
        t_in = (k - 1) * DT / T_LOAD_MAX
        inp = torch.cat([s, torch.from_numpy(cmd.astype(np.float32)),
                         torch.from_numpy(t_in.astype(np.float32))[:, None]], 1)  # fmt: skip
        mu, ls, hc = model(inp[:, None], hc)
        mu, ls = mu[:, 0], ls[:, 0]
        y = mu + kappa * ls.exp() * torch.randn(mu.shape, generator=gen)
        s_new = s + y[:, :N_STATE] * scale[:N_STATE]
        m_hat = norm.decode_mass(y[:, N_STATE]).numpy()
        # the samples between the block ends, in signal units
        e0 = s[:, :N_OBS].numpy() * obs_std + obs_mean
        e1 = s_new[:, :N_OBS].numpy() * obs_std + obs_mean
        for j in range(1, B + 1):
            live = ~ended
            if not live.any():
                break
            x = e0 + (e1 - e0) * (j / B)
            moved, *marks = progress_step(*marks, x[:, LIFT], x[:, TILT], x[:, V])
            since = np.where(moved, 0, since + 1)
            ex = reached_exit(x[:, TILT])
            stuck = since >= STUCK_STEPS
            limit = k + 1 >= LOAD_STEPS_MAX
            now = live & (ex | stuck | limit)
            filled[now] = ex[now]
            mass[now] = m_hat[now]
            tload[now] = (k[now] + 1) * DT
            ended |= now
            k = np.where(live, k + 1, k)
        s = s_new
        if ended.all():
            break
    mass[~ended] = m_hat[~ended]
    shape = (repeats, n_p, n_s)
    return {"filled": filled.reshape(shape).mean(0), "mass": mass.reshape(shape).mean(0),
            "time": tload.reshape(shape).mean(0), "members": 1}  # fmt: skip


@torch.no_grad()
def h_dream(model, scale, data: Data, spread: np.ndarray) -> dict:
    """eval-wm's h = dream for the coarse model: primed on each filling's first 10 %, then
    free (κ = 0) under its recorded commands (block means); RMSE of the samples from the
    priming's end + 1 on (linear between block ends) ÷ `spread`, and the final-mass MAPE."""
    obs_std = np.array(data.norm.obs_std)
    sq, count, ape = np.zeros(N_OBS), 0, []
    for x, a, m in zip(data.x, data.a, data.m, strict=True):
        n = len(x)
        p = prime_length(n)
        o = p % B
        st, c = block_states(x, a, o)
        kp = (p - o) // B  # primed blocks (the last ends at sample p - 1)
        if kp < 1 or len(st) <= kp:
            continue
        tb = (o + B * np.arange(len(st)) + B - 1) * DT / T_LOAD_MAX
        inp = np.concatenate([st[:-1], c[1:], tb[:-1, None]], 1).astype(np.float32)
        hc = None
        if kp > 1:
            _, _, hc = model(torch.from_numpy(inp[None, : kp - 1]))
        cur = torch.from_numpy(st[kp - 1][None].astype(np.float32))
        ends = [cur[0, :N_OBS].numpy()]
        m_hat = 0.0
        for b in range(kp, len(st)):
            step = torch.cat([cur, torch.from_numpy(inp[None, b - 1, N_STATE:])], 1)
            mu, _, hc = model(step[:, None], hc)
            cur = cur + mu[:, 0, :N_STATE] * scale[:N_STATE]
            m_hat = float(mu[0, 0, N_STATE])
            ends.append(cur[0, :N_OBS].numpy())
        ends = np.stack(ends)  # at samples o + B·b - 1, b = kp … len(st)
        frac = np.arange(1, B + 1)[None, :, None] / B
        pred = (ends[:-1, None] + (ends[1:] - ends[:-1])[:, None] * frac).reshape(-1, N_OBS)
        pred = pred[: n - p]  # samples p … n - 1 (the last block was padded)
        err = (pred[1:] - x[p + 1 :]) * obs_std
        sq += (err**2).sum(0)
        count += len(err)
        m_kg = float(data.norm.decode_mass(torch.tensor(m)))
        ape.append(abs(float(data.norm.decode_mass(torch.tensor(m_hat))) - m_kg) / m_kg)
    rel = np.sqrt(sq / max(count, 1)) / spread
    return {"rmse_rel": dict(zip(OBSERVATIONS, rel.tolist(), strict=True)),
            "mass_mape": 100 * float(np.mean(ape)), "fillings": len(ape)}  # fmt: skip


def by_family(field: dict, dream: dict, families: list[str]) -> dict:
    """Per family: the field's and the dream's filled share and mean loading time, and the
    time Spearman over the programs the field always fills (where failures do not mix in)."""
    fam = np.array(families)
    out = {}
    for name in dict.fromkeys(families):
        s = fam == name
        out[name] = {"field_filled": float(field["filled"][s].mean()),
                     "dream_filled": float(dream["filled"][s].mean()),
                     "field_time_s": float(field["time"][s].mean()),
                     "dream_time_s": float(dream["time"][s].mean())}  # fmt: skip
    always = field["filled"].all(1)
    out["always_filled_in_the_field"] = {
        "programs": int(always.sum()),
        "mass_spearman": spearman(dream["mass"].mean(1)[always], field["mass"].mean(1)[always]),
        "time_spearman": spearman(dream["time"].mean(1)[always], field["time"].mean(1)[always]),
    }
    return out


def summary(field: dict, dream: dict, families: list[str]) -> dict:
    """The counterfactual benchmark's headline figures, and `by_family`'s."""
    m = compare(field, dream, families)
    return {
        "mass_spearman": m["mass"]["spearman"],
        "time_spearman": m["time"]["spearman"],
        "mass_per_family": m["mass"]["per_family_spearman"],
        "time_per_family": m["time"]["per_family_spearman"],
        "mass_mae_kg": m["mass"]["mae"],
        "time_mae_s": m["time"]["mae"],
        "filled_disagreement": m["filled"]["disagreement"],
        "dream_filled_share": m["filled"]["dream_share"],
        "field_filled_share": m["filled"]["field_share"],
        "reward_spearman": m["reward"]["spearman"],
        "by_family": by_family(field, dream, families),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=Path, required=True, help="a pipeline run directory")
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--epochs", type=int, default=60)
    p.add_argument("--seeds", default="0", help="coarse models to train (seeds)")
    p.add_argument("--programs", type=int, default=200)
    p.add_argument("--states", type=int, default=4)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    torch.set_num_threads(1)
    data_dir = args.run / "data"
    needed = [data_dir / "fills.parquet", data_dir / "validation.parquet",
              args.run / "eval_wm" / "metrics.json",
              args.run / "models" / "world_model"]  # fmt: skip
    missing = [str(f) for f in needed if not f.exists()]
    if missing:
        raise SystemExit(f"--run {args.run}: not a finished `dreamfill pipeline` run directory; "
                         f"missing {', '.join(missing)}")  # fmt: skip
    if args.json is not None and args.json.exists():
        raise SystemExit(f"{args.json} exists; choose another file or remove it first")
    paths = [data_dir / "fills.parquet", *sorted(data_dir.glob("explore-*.parquet"))]
    fills = combine_fills([read_fills(f) for f in paths])
    train_f, test_f = split_fills(fills, 0.05, seed=0)
    norm = Normalizer.fit(train_f)
    data = Data(fills, norm)
    held_out = np.isin(data.fill_ids, test_f["fill_id"].unique().to_numpy())
    train_idx, test_idx = np.flatnonzero(~held_out), np.flatnonzero(held_out)
    print(f"{len(data.fill_ids)} fillings ({len(test_idx)} held out) from {len(paths)} files")

    # eval-wm's h = dream set: the validation fillings after the paper's filter
    val_f, _ = filter_fills(read_fills(data_dir / "validation.parquet"))
    val = Data(val_f, norm)
    truth = np.concatenate([x[WARMUP + 1 :] for x in val.x]) * np.array(norm.obs_std)
    spread = truth.std(0)
    member0 = json.loads((args.run / "eval_wm" / "metrics.json").read_text())["members"][0]
    print(f"15 ms world model member 0, h = dream (eval-wm): {member0}")

    config = CounterfactualConfig(n_programs=args.programs, n_states=args.states)
    machine, piles, seeds, records = _operator_runs(config)
    rng = np.random.default_rng([config.seed, 0xC0F])
    other = CounterfactualConfig(n_programs=args.programs, n_states=args.states,
                                 seed=config.seed + 7919)  # fmt: skip
    _, _, _, op_records = _operator_runs(other)
    op_cmds = [r.act[_loading(r)] for r in op_records if r.exit_index > r.penetration_index]
    programs, families = make_programs(config.n_programs, op_cmds, rng)
    t0 = time.perf_counter()
    field, _ = run_field(machine, piles, seeds, records, programs)
    print(f"field: {time.perf_counter() - t0:.0f} s")

    members = load_ensemble(args.run / "models" / "world_model", map_location="cpu")
    wm_norm = members[0].normalizer
    priming = priming_from_records(records, wm_norm, "cpu")
    out: dict = {"run": str(args.run), "hidden": args.hidden, "programs": args.programs,
                 "states": args.states, "kappa": config.kappa, "fine_h_dream": member0}  # fmt: skip
    fine = {}
    wms = {"ensemble": [c.model for c in members], "member 0": [members[0].model]}
    for name, models in wms.items():
        t0 = time.perf_counter()
        d = run_dream(models, wm_norm, priming, programs, config.kappa, config.dream_repeats,
                      config.seed)  # fmt: skip
        fine[name] = summary(field, d, families)
        print(f"15 ms world model, {name}: {fine[name]} ({time.perf_counter() - t0:.0f} s)")
    out["fine"] = fine
    out["coarse"] = {}
    for seed in (int(s) for s in args.seeds.split(",")):
        t0 = time.perf_counter()
        model, scale, info = train(data, train_idx, test_idx, args.hidden, args.epochs, seed)
        train_s = time.perf_counter() - t0
        res = {"h_dream": h_dream(model, scale, val, spread)}
        print(f"coarse seed {seed}, h = dream: {res['h_dream']}")
        for kappa in (config.kappa, 0.0):
            d = coarse_dream(model, scale, norm, records, programs, kappa, config.dream_repeats,
                             config.seed)  # fmt: skip
            res[f"kappa={kappa}"] = summary(field, d, families)
        out["coarse"][str(seed)] = {**info, "train_s": train_s, **res}
        print(f"coarse seed {seed}: {info}, {train_s:.0f} s; {res}")
    if args.json:
        write_text_atomic(args.json, json.dumps(out, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

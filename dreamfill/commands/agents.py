"""CLI commands of the agents stage: train-il, train-agent, finetune-il."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dreamfill.agents.config import FOLLOW, AgentConfig, FinetuneConfig, ILConfig

# torch, SB3 and the field are imported inside the commands (`dreamfill --help` stays fast).

IL, FINETUNE, AGENT = ILConfig(), FinetuneConfig(), AgentConfig()
"""The defaults of train-il, finetune-il and train-agent: their configurations' own."""


def register(app: typer.Typer) -> None:
    """Add this stage's commands to the `dreamfill` app."""

    @app.command("train-il")
    def train_il_cmd(
        data: Annotated[Path, typer.Option(help="imitation set: fills Parquet of one expert")],
        out: Annotated[Path, typer.Option(help="model directory to write (kind baseline)")],
        epochs: Annotated[int, typer.Option(help="passes over the training windows")] = IL.epochs,
        lr: Annotated[float, typer.Option(help="Adam learning rate")] = IL.lr,
        batch_size: Annotated[int, typer.Option(help="windows per gradient step")] = IL.batch_size,
        seed: Annotated[int, typer.Option(help="seed (split, weights, batch order)")] = IL.seed,
        overwrite: Annotated[bool, typer.Option(help="replace an existing --out")] = False,
    ) -> None:
        """Train the imitation baseline (Fig. 9: 1-D CNN over 16 samples of 5 inputs)."""
        from dreamfill.agents.baseline import train_il

        config = ILConfig(epochs=epochs, lr=lr, batch_size=batch_size, seed=seed)
        r = train_il(data, out, config, overwrite=overwrite)
        typer.echo(
            f"wrote {out}: held-out MSE {r.test_loss:.5f} (train {r.train_loss:.5f}, "
            f"before training {r.first_loss:.5f}), {r.epochs} epochs in {r.seconds:.1f} s"
        )

    @app.command("train-agent")
    def train_agent_cmd(
        model: Annotated[Path, typer.Option(help="world-model checkpoint (or train-wm run) dir")],
        data: Annotated[Path, typer.Option(help="fills Parquet to prime the dreams on")],
        out: Annotated[Path, typer.Option(help="run directory (last/, best/, curves, figure)")],
        episodes: Annotated[int, typer.Option(help="dream episodes to train for")] = AGENT.episodes,
        n_envs: Annotated[int, typer.Option(help="dreams stepped together")] = AGENT.n_envs,
        n_steps: Annotated[
            int, typer.Option(help="SB3 n_steps per dream (0: ceil(512 / n_envs))")
        ] = AGENT.n_steps,
        eval_every: Annotated[
            int, typer.Option(help="episodes between evaluations")
        ] = AGENT.eval_every,
        eval_dreams: Annotated[int, typer.Option(help="dreams per evaluation")] = AGENT.eval_dreams,
        field_fillings: Annotated[
            int, typer.Option(help="field fillings per evaluation (0: none)")
        ] = AGENT.field_fillings,
        kappa: Annotated[
            float, typer.Option(help="dream temperature (Table 1's tau)")
        ] = AGENT.kappa,
        guard: Annotated[
            str, typer.Option(help="ensemble guard: none, penalty (MOPO) or terminate (MOReL)")
        ] = AGENT.guard,
        guard_lambda: Annotated[
            float, typer.Option(help="λ of --guard penalty")
        ] = AGENT.guard_lambda,
        guard_threshold: Annotated[
            float, typer.Option(help="disagreement that halts a dream (--guard terminate)")
        ] = AGENT.guard_threshold,
        reward_mass: Annotated[
            str, typer.Option(help="m̂ of the reward: the followed ensemble member's (followed) "
                                   "or every member's mean (mean)")
        ] = AGENT.reward_mass,
        shared_start: Annotated[
            bool,
            typer.Option(help="prime the dreams on the entry program's span (else 10 %)"),
        ] = AGENT.shared_start,
        time_limit: Annotated[
            str,
            typer.Option(help="the dream's 22.5 s rule: truncate (SB3 bootstraps) or fail "
                              "(the episode ends with reward 0, as the field's filling does)"),
        ] = AGENT.time_limit,
        init_command: Annotated[
            str,
            typer.Option(help="initial actor: imitate (the recorded commands), operator, zero"),
        ] = AGENT.init_command,
        critic_warmup: Annotated[
            int,
            typer.Option(help="episodes of the initial actor whose returns the critic is "
                              "fitted to before PPO (0: a random critic, the paper's)"),
        ] = AGENT.critic_warmup,
        select: Annotated[
            str,
            typer.Option(help="best/ by the dream's reward, the field's (training piles), "
                              "the return in the other ensemble members' dreams (others) or "
                              "the mean return in every member's dream (every)"),
        ] = AGENT.select,
        seed: Annotated[int, typer.Option(help="seed")] = AGENT.seed,
        restarts: Annotated[
            int, typer.Option(help="PPO runs from seeds seed…; --choose's best is kept")
        ] = AGENT.restarts,
        choose: Annotated[
            str,
            typer.Option(help="restarts judged in their own dream (own) or, restart k beside "
                              "ensemble member k, in the other members' dreams (others) or in "
                              "every member's (all); or all beside, and judged in, the member "
                              "that fits its held-out fillings best (fittest) or whose dream "
                              "predicts --validation's final masses best (validated)"),
        ] = AGENT.choose,
        judge: Annotated[
            str,
            typer.Option(help="restarts scored in --choose's dreams (member) or in every "
                              "ensemble member's dream, the mean (every)"),
        ] = AGENT.judge,
        validation: Annotated[
            Path | None,
            typer.Option(help="fills file (e.g. the validation set) that --choose validated "
                              "scores the ensemble members on"),
        ] = None,
        member: Annotated[
            int, typer.Option(help="ensemble member the dreams follow and the policy runs beside")
        ] = AGENT.member,
        follow: Annotated[
            str,
            typer.Option(help=f"the dreams run --member's dynamics (member) or a member drawn "
                              f"per episode, the policy still reading --member's state (drawn); "
                              f"one of {FOLLOW}"),
        ] = AGENT.follow,
        device: Annotated[str, typer.Option(help="cpu, cuda or cuda:N")] = AGENT.device,
        precision: Annotated[
            str, typer.Option(help="the dreams' LSTM matrix multiply: float32 or bfloat16")
        ] = AGENT.precision,
        compile: Annotated[
            bool, typer.Option(help="torch.compile each agent step of the training dreams "
                                    "whole (on CPU it needs a C++ compiler)")
        ] = AGENT.compile,
        jobs: Annotated[
            int, typer.Option(help="restarts trained at once, in processes sharing the torch "
                                   "threads")
        ] = 1,
        resume: Annotated[bool, typer.Option(help="continue the run in --out from last/")] = False,
    ) -> None:
        """Train the wm_controller: PPO (Table 1) in the dream (BatchedDreamEnv)."""
        from dreamfill.agents.wm import train_agent

        config = AgentConfig(episodes=episodes, n_envs=n_envs, n_steps=n_steps,
                             eval_every=eval_every, eval_dreams=eval_dreams,
                             field_fillings=field_fillings, kappa=kappa, seed=seed,
                             device=device, guard=guard, guard_lambda=guard_lambda,
                             guard_threshold=guard_threshold, reward_mass=reward_mass,
                             shared_start=shared_start, time_limit=time_limit,
                             init_command=init_command, critic_warmup=critic_warmup,
                             select=select,
                             restarts=restarts, choose=choose, judge=judge,
                             member=member, follow=follow, precision=precision,
                             compile=compile)  # fmt: skip
        r = train_agent(model, data, out, config, resume=resume, jobs=jobs,
                        validation=validation)
        t = r.timing
        last = r.evals[-1] if r.evals else {}
        typer.echo(
            f"wrote {out}: {r.episodes} episodes, {r.timesteps} agent steps in {r.seconds:.1f} s "
            f"({t['episodes_per_s']:.1f} episodes/s while learning; dream {t['dream_s']:.1f} s, "
            f"rollout {t['rollout_s']:.1f} s, gradient {t['gradient_s']:.1f} s, "
            f"evaluation {t['eval_s']:.1f} s); last evaluation: dream reward "
            f"{last.get('dream_reward', float('nan')):.3f}, field reward "
            f"{last.get('field_reward', float('nan')):.3f}"
        )

    @app.command("finetune-il")
    def finetune_il_cmd(
        policy: Annotated[Path, typer.Option(help="baseline model directory (train-il --out)")],
        out: Annotated[Path, typer.Option(help="model directory to write (kind baseline_rl)")],
        material: Annotated[
            str, typer.Option(help="material of the target pile")
        ] = FINETUNE.material,
        machine: Annotated[
            str, typer.Option(help="machine of the field catalogue")
        ] = FINETUNE.machine,
        fillings: Annotated[
            int, typer.Option(help="fillings on the field, in total")
        ] = FINETUNE.fillings,
        parallel: Annotated[
            int, typer.Option(help="piles filled side by side")
        ] = FINETUNE.parallel,
        eval_fillings: Annotated[
            int, typer.Option(help="test fillings before and after (not part of the fine-tune)")
        ] = FINETUNE.eval_fillings,
        seed: Annotated[int, typer.Option(help="seed")] = FINETUNE.seed,
        overwrite: Annotated[bool, typer.Option(help="replace an existing --out")] = False,
    ) -> None:
        """Fine-tune the baseline with RL (AWR, dense reward) on the target pile in 20 fillings."""
        from dreamfill.agents.finetune import finetune_il

        config = FinetuneConfig(material=material, machine=machine, fillings=fillings,
                                parallel=parallel, eval_fillings=eval_fillings,
                                seed=seed)  # fmt: skip
        r = finetune_il(policy, out, config, overwrite=overwrite)
        ok = sum(row["outcome"] == "filled" for row in r.fillings)
        typer.echo(f"wrote {out}: {len(r.fillings)} fillings ({ok} filled) in {r.seconds:.1f} s")
        for label, s in (("before", r.before), ("after", r.after)):
            if s:
                typer.echo(
                    f"  {label}: mass {s['mass_mean']:.0f} kg, loading time "
                    f"{s['loading_time_mean']:.2f} s, success {s['success_rate']:.0%}, reward "
                    f"{s['reward_mean']:.3f} over {s['fillings']} fillings"
                )

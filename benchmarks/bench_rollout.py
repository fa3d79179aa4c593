"""Object-rollout speed against its bounds and against TorchRL's RSSMRollout (issue 7).

Run by hand (not a test) and record the figures in benchmarks/RESULTS.md:

    python benchmarks/bench_rollout.py                          # every figure, paper widths
    python benchmarks/bench_rollout.py --threads 1 --clock cpu  # robust on a shared machine
    python benchmarks/bench_rollout.py --device cuda --bf16     # GPU, bf16 autocast

Every figure is timed once per round, all figures in turn, for ``--rounds`` rounds after
``--warmup`` untimed calls each; the script prints medians and, for ratios, the median of the
per-round ratios, so that a change of load on a shared machine hits numerator and denominator
alike. Figures:

- **bound**: the bare recurrent bound, H steps of ``nn.GRUCell(Z -> D_h)`` over B·N rows.
- **eval all / eval quarter**: the full model's eval forward (``make_riskworld(RiskWorldConfig.paper())``)
  on a batch of B frames × N candidates, all valid / a quarter valid (leading, the data's
  nearest-first layout; and "scattered": per-frame counts from N/8 to 3N/8 at random slots, where
  the encoder's compaction cuts only to the largest count); its stages (encoder, rollout,
  heads) against the bound; the paper's rollout alone, fast path and reference path.
- **design checks**: the step head in CPU-cache-sized chunks against one pass; the two matmuls
  that read h_{k-1} (GRU hidden side, prior's first layer) separate against one concatenated.
- **rollout vs TorchRL**: ``ObjectRSSMRollout.roll`` (fast path) and ``initial`` + ``step`` (reference
  path) against TorchRL's ``RSSMRollout`` (and a plain-torch loop over the same TorchRL modules) at
  the nearest equivalent sizes: h 256, z 64, MLP width 256, action 2, B·N rows, H steps, both
  sampling z; forward under ``no_grad`` and forward + backward.
- **monitor**: per-frame latency of the online monitor ``rl.transforms.RiskMonitor`` at batch 1 ×
  N candidates with a full K-frame history (window building + one model call; paper widths
  without video features, which the monitor does not read), and the bound over its N rows.

With ``--bf16`` every figure runs under bf16 autocast (and the script prints how far the risk
logits move); ``--compile`` adds the rollout with its loop compiled (``compile_loop``).
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import statistics

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from timing import CLOCKS, interleaved_seconds, median_ratio, synchronizer  # benchmarks/timing.py
from torch import nn
from tqdm import tqdm

from torchrl_riskworld import RiskWorldConfig, keys, make_dummy_batch, make_riskworld
from torchrl_riskworld.cli import CommandParser, add_verbose_flag
from torchrl_riskworld.modules.rssm import ObjectRSSMPosterior, ObjectRSSMPrior, ObjectRSSMRollout
from torchrl_riskworld.testing import make_dummy_clip

TORCHRL_ACTION_DIM = 2  # TorchRL's prior needs an action; ours reads the same 2-d ego action then


def per_step_macs(*modules: nn.Module) -> int:
    """Multiply-accumulates per row and step of modules whose every matrix is used once a step."""
    return sum(p.numel() for m in modules for p in m.parameters() if p.dim() == 2)


def full_model(cfg: RiskWorldConfig, batch: int, objects: int, valid: int, device, scattered: bool = False):
    """The model and a batch with ``valid`` candidates per frame leading (the data's layout: nearest first),
    or, ``scattered``, per-frame counts drawn around ``valid`` (from valid/2 to 3·valid/2) at random slots."""
    model = make_riskworld(cfg).eval().to(device)
    generator = torch.Generator().manual_seed(0)
    td = make_dummy_batch(cfg, batch, num_objects=objects, generator=generator).to(device)
    if scattered:
        counts = torch.randint(valid // 2, valid + valid // 2 + 1, (batch, 1), generator=generator)
        rank = (
            torch.rand(batch, objects, generator=generator).argsort(-1).argsort(-1)
        )  # a random order per frame
        mask = (rank < counts).to(device)
    else:
        mask = torch.zeros(batch, objects, dtype=torch.bool, device=device)
        mask[:, :valid] = True  # candidates come nearest first: the valid ones lead
    td.set(keys.OBJECT_MASK, mask)
    return model, td


def object_rollout(cfg: RiskWorldConfig, action_dim: int, device) -> ObjectRSSMRollout:
    dims = dict(
        belief_dim=cfg.belief_dim, state_dim=cfg.state_dim, hidden_dim=cfg.hidden_dim, min_std=cfg.min_std
    )
    return ObjectRSSMRollout(
        prior=ObjectRSSMPrior(action_dim=action_dim, **dims),
        posterior=ObjectRSSMPosterior(token_dim=cfg.hidden_dim, **dims),
        token_dim=cfg.hidden_dim,
        hidden_dim=cfg.hidden_dim,
        horizon=cfg.horizon,
    ).to(device)


def torchrl_rollout(cfg: RiskWorldConfig, device):
    """TorchRL's RSSMRollout wired as in its Dreamer recipe, at our widths; and its prior/posterior."""
    from torchrl.data import Unbounded
    from torchrl.modules.models.model_based import RSSMPosterior, RSSMPrior, RSSMRollout

    A, D_h, Z = TORCHRL_ACTION_DIM, cfg.belief_dim, cfg.state_dim
    # TorchRL's prior needs hidden_dim == rnn_hidden_dim; the observation embedding is the token width.
    prior = RSSMPrior(Unbounded(shape=(A,)), hidden_dim=D_h, rnn_hidden_dim=D_h, state_dim=Z, action_dim=A)
    posterior = RSSMPosterior(hidden_dim=D_h, state_dim=Z, rnn_hidden_dim=D_h, obs_embed_dim=cfg.hidden_dim)
    prior, posterior = prior.to(device), posterior.to(device)
    rollout = RSSMRollout(
        TensorDictModule(
            prior,
            in_keys=["state", "belief", "action"],
            out_keys=[("next", "prior_mean"), ("next", "prior_std"), "_", ("next", "belief")],
        ),
        TensorDictModule(
            posterior,
            in_keys=[("next", "belief"), ("next", "encoded_latents")],
            out_keys=[("next", "posterior_mean"), ("next", "posterior_std"), ("next", "state")],
        ),
    )
    return rollout, prior, posterior


def monitor_step(cfg: RiskWorldConfig, objects: int, frames: int, device, prepare=None):
    """One frame of ``rl.transforms.RiskMonitor`` at batch 1 × ``objects`` candidates: a function doing it.

    ``prepare``: applied to the eval-mode model before the monitor takes it (a quantiser, say).

    The monitor reads object states only (it refuses a model that reads video features), so the
    model is ``cfg`` with ``use_world_features=False``. Frames come from an in-memory clip whose
    ``objects`` actors are all present; the monitor is primed with K frames first, so that every
    timed call builds a full K-frame window, as in steady use. Each call is what a TransformedEnv
    step runs: ``RiskMonitor._call`` (append the frame, build the window, one model call).
    """
    from torchrl_riskworld.rl.transforms import RiskMonitor
    from torchrl_riskworld.rl.world import world_rows

    cfg = cfg.replace(use_world_features=False)
    model = make_riskworld(cfg).eval().to(device)
    if prepare is not None:
        model = prepare(model)
    monitor = RiskMonitor(model, history_len=cfg.history_len, threshold=cfg.threshold)
    K = cfg.history_len
    clip, _ = make_dummy_clip(
        num_frames=K + frames, num_actors=objects, generator=torch.Generator().manual_seed(0)
    )
    clip.set(keys.CLIP_ACTOR_PRESENT, torch.ones_like(clip.get(keys.CLIP_ACTOR_PRESENT)))
    ids = clip.get(keys.CLIP_ACTOR_ID)[0]  # [N] the env's slots: every actor, a fixed order

    def observation(t: int) -> TensorDict:
        ego, rows = world_rows(clip, t, ids)
        return TensorDict(
            {keys.WORLD_EGO: ego[None], keys.WORLD_OBJECTS: rows[None], keys.OBJECT_ID: ids[None]},
            batch_size=[1],
        )

    monitor._reset(None, observation(0))  # the hooks a TransformedEnv calls on reset and step
    for t in range(1, K):
        monitor._call(observation(t))
    upcoming = iter(range(K, K + frames))
    sync = synchronizer(device)

    def run():
        out = monitor._call(observation(next(upcoming)))
        assert int((out.get(keys.MONITOR_RISK) > 0).sum()) == objects, "every candidate should be scored"
        sync()

    return run


def main() -> None:
    parser = CommandParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=8, help="B, frames per eval batch")
    parser.add_argument("--objects", type=int, default=64, help="N, candidates per frame")
    parser.add_argument(
        "--rounds", type=int, default=7, help="timed rounds (medians over rounds are printed)"
    )
    parser.add_argument("--warmup", type=int, default=1, help="untimed calls of each figure before timing")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="wall time, or process CPU time (see timing.py)",
    )
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    parser.add_argument("--bf16", action="store_true", help="run every figure under bf16 autocast")
    parser.add_argument(
        "--compile", action="store_true", help="also time roll() with its loop compiled (torch.compile)"
    )
    parser.add_argument(
        "--compile-mode", default=None, help="torch.compile mode, e.g. reduce-overhead (CUDA graphs)"
    )
    add_verbose_flag(parser)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.objects < 4:
        parser.error("--objects must be >= 4 (a quarter of them are valid in one figure)")
    device = torch.device(args.device)
    sync = synchronizer(device)
    cfg = RiskWorldConfig.paper()
    B, N, H = args.batch, args.objects, cfg.horizon
    R = B * N
    print(
        f"# torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{platform.processor() or platform.machine()}, "
        f"device {device}, clock {args.clock}, bf16 {args.bf16}, {args.rounds} rounds"
    )
    torch.manual_seed(0)

    def no_grad(fn):
        def run():
            with torch.no_grad():
                fn()
            sync()

        return run

    # The bare recurrent bound.
    cell = nn.GRUCell(cfg.state_dim, cfg.belief_dim).to(device)
    z, h0 = torch.randn(R, cfg.state_dim, device=device), torch.randn(R, cfg.belief_dim, device=device)

    def bound_of(rows: int):
        def run():
            with torch.no_grad():
                h = h0[:rows]
                for _ in range(H):
                    h = cell(z[:rows], h)
            sync()

        return run

    bound = bound_of(R)

    # The full model, all valid and a quarter valid.
    model, td_all = full_model(cfg, B, N, N, device)
    _, td_quarter = full_model(cfg, B, N, N // 4, device)
    _, td_scattered = full_model(cfg, B, N, N // 4, device, scattered=True)

    def forward(td):
        def run():
            with torch.no_grad():
                model(td.clone(False))
            sync()

        return run

    # The object rollout against TorchRL's.
    ours = object_rollout(cfg, TORCHRL_ACTION_DIM, device)
    ours.sample = True  # TorchRL's rollout always samples
    theirs, their_prior, their_posterior = torchrl_rollout(cfg, device)
    token = torch.randn(R, cfg.hidden_dim, device=device)
    action = torch.randn(R, H, TORCHRL_ACTION_DIM, device=device)
    latents = torch.randn(R, H, cfg.hidden_dim, device=device)
    their_td = TensorDict(
        {
            "state": torch.zeros(R, H, cfg.state_dim),
            "belief": torch.zeros(R, H, cfg.belief_dim),
            "action": action,
            ("next", "encoded_latents"): latents,
        },
        batch_size=[R, H],
        device=device,
    )

    def ours_fast():
        return ours.roll(token, action)[0]

    def ours_reference():  # initial + step, keeping what roll() returns
        h, *_ = ours.initial(token)
        beliefs, states = [], []
        for a in action.unbind(1):
            h, z = ours.step(h, a)
            beliefs.append(h)
            states.append(z)
        return torch.stack(beliefs, dim=1), torch.stack(states, dim=1)

    def torchrl_module():
        return theirs(their_td.clone(False)).get(("next", "belief"))

    # TorchRL's modules, called in a plain loop: its math without the TensorDict bookkeeping
    def torchrl_plain():
        state, belief = their_td.get("state")[:, 0], their_td.get("belief")[:, 0]
        beliefs = []
        for a, e in zip(action.unbind(1), latents.unbind(1), strict=True):
            *_, belief = their_prior(state, belief, a)
            *_, state = their_posterior(belief, e)
            beliefs.append(belief)
        return torch.stack(beliefs, dim=1)

    def with_backward(fn):
        def run():
            fn().square().mean().backward()
            sync()

        return run

    # The two matmuls that read h_{k-1} (GRU hidden side, prior's first layer): separate or as one.
    rollout_module = model.rollout.module
    w_hh, b_hh = rollout_module.cell.weight_hh, rollout_module.cell.bias_hh
    w_prior, b_prior = rollout_module.prior.input_layer()  # [hidden, D_h]: the paper's prior reads no action
    w_cat, b_cat = torch.cat((w_hh, w_prior)).detach(), torch.cat((b_hh, b_prior)).detach()

    def matmuls_separate():
        with torch.no_grad():
            for _ in range(H):
                F.linear(h0, w_hh, b_hh), F.linear(h0, w_prior, b_prior)
        sync()

    def matmuls_fused():
        with torch.no_grad():
            for _ in range(H):
                F.linear(h0, w_cat, b_cat)
        sync()

    # Where the eval forward's time goes: its stages, each on the inputs the previous one wrote.
    with torch.no_grad():
        td_out = model(td_all.clone(False))

    def stage(module, td):
        def run():
            with torch.no_grad():
                module(td.clone(False))
            sync()

        return run

    # The step head over all B·N·H rows: in CPU-cache-sized chunks (as it runs) or in one pass.
    step_head, beliefs = model.heads.module.step, td_out.get(keys.BELIEF)

    def step_head_one_pass():
        with torch.no_grad():
            step_head.net(beliefs)
        sync()

    # The paper's rollout (no action, eval: posterior/prior means) on the B·N tokens: fast and reference
    # paths.
    paper_token = td_out.get(keys.OBJECT_TOKEN).reshape(R, -1)

    def paper_reference():
        h, *_ = rollout_module.initial(paper_token)
        beliefs, states = [], []
        for _ in range(H):
            h, z = rollout_module.step(h)
            beliefs.append(h)
            states.append(z)
        return torch.stack(beliefs, dim=1), torch.stack(states, dim=1)

    figures = {
        "bound": bound,
        "eval all": forward(td_all),
        "eval quarter": forward(td_quarter),
        "eval quarter, scattered": forward(td_scattered),
        "paper rollout fast": no_grad(lambda: rollout_module.roll(paper_token)),
        "paper rollout reference": no_grad(paper_reference),
        "stage encoder": stage(model.encoder, td_all),
        "stage rollout": stage(model.rollout, td_out),
        "stage heads": stage(model.heads, td_out),
        "step head chunked": no_grad(lambda: step_head(beliefs)),
        "step head one pass": step_head_one_pass,
        "matmuls separate": matmuls_separate,
        "matmuls fused": matmuls_fused,
    }
    rollouts = {
        "ours fast": ours_fast,
        "ours reference": ours_reference,
        "TorchRL RSSMRollout": torchrl_module,
        "TorchRL plain loop": torchrl_plain,
    }
    if args.compile:
        compiled = object_rollout(cfg, TORCHRL_ACTION_DIM, device)
        compiled.load_state_dict(ours.state_dict())
        compiled.sample = True
        compiled.compile_loop(mode=args.compile_mode)
        rollouts["ours fast, compiled loop"] = lambda: compiled.roll(token, action)[0]
    figures.update({f"{name} (fwd)": no_grad(fn) for name, fn in rollouts.items()})
    rollouts["ours reference"] = lambda: ours_reference()[0]
    figures.update({f"{name} (fwd+bwd)": with_backward(fn) for name, fn in rollouts.items()})
    figures["monitor"] = monitor_step(cfg, N, args.warmup + args.rounds, device)
    figures["bound, monitor rows"] = bound_of(N)

    autocast = torch.autocast(device.type, dtype=torch.bfloat16) if args.bf16 else contextlib.nullcontext()
    progress = tqdm(total=len(figures) * (args.warmup + args.rounds), desc="timing", leave=False)

    def counted(fn):
        def run():
            fn()
            progress.update()

        return run

    ours.train()  # for the backward figures; forward figures sample either way
    theirs.train()
    with autocast:
        times = interleaved_seconds(
            {k: counted(f) for k, f in figures.items()}, args.rounds, args.warmup, CLOCKS[args.clock]
        )
    progress.close()

    def ms(name: str) -> str:
        return f"{statistics.median(times[name]) * 1e3:.1f} ms"

    print(f"bound: {H} x GRUCell({cfg.state_dim} -> {cfg.belief_dim}) over {R} rows: {ms('bound')}")
    ratio = median_ratio(times, "eval all", "bound")
    print(
        f"eval forward, paper widths, {B} x {N} candidates (all valid), H={H}: {ms('eval all')} = "
        f"{ratio:.2f} x bound (target <= 1.5)"
    )
    ratio = median_ratio(times, "eval quarter", "eval all")
    print(
        f"eval forward, {N // 4} of {N} valid: {ms('eval quarter')} = {ratio:.2f} x all valid (target <= "
        "0.35)"
    )
    ratio = median_ratio(times, "eval quarter, scattered", "eval all")
    print(
        f"eval forward, {N // 8}-{N // 4 + N // 8} of {N} valid per frame at random slots: "
        f"{ms('eval quarter, scattered')} = {ratio:.2f} x all valid"
    )
    stages = ", ".join(
        f"{name} {median_ratio(times, f'stage {name}', 'bound'):.2f}"
        for name in ("encoder", "rollout", "heads")
    )
    print(f"eval forward stages (all valid), x bound: {stages}")
    print(
        f"the paper's rollout (eval, means) over {R} rows: fast {ms('paper rollout fast')} = "
        f"{median_ratio(times, 'paper rollout fast', 'bound'):.2f} x bound; reference (initial + step) "
        f"{ms('paper rollout reference')} = "
        f"{median_ratio(times, 'paper rollout reference', 'paper rollout fast'):.2f} x fast"
    )
    ratio = median_ratio(times, "step head chunked", "step head one pass")
    print(
        f"step head over {R * H} rows: chunked {ms('step head chunked')}, one pass "
        f"{ms('step head one pass')} "
        f"= {ratio:.2f} x one pass"
    )
    ratio = median_ratio(times, "matmuls fused", "matmuls separate")
    print(
        f"{H} x the two h_(k-1) matmuls over {R} rows ([{w_hh.shape[0]} + {w_prior.shape[0]}] x "
        f"{w_hh.shape[1]}): "
        f"separate {ms('matmuls separate')}, one concatenated {ms('matmuls fused')} = {ratio:.2f} x separate"
    )
    print(
        f"rollout per-step MACs per row: ours {per_step_macs(ours.prior, ours.cell):,}, "
        f"TorchRL {per_step_macs(their_prior, their_posterior):,}"
    )
    for part in ("fwd", "fwd+bwd"):
        base = f"ours fast ({part})"
        for name in rollouts:
            figure = f"{name} ({part})"
            print(
                f"rollout {part}, {R} rows, H={H}, {name}: {ms(figure)} = "
                f"{median_ratio(times, figure, base):.2f} x ours fast"
            )
    print(
        "TorchRL RSSMRollout / ours fast, fwd: "
        f"{median_ratio(times, 'TorchRL RSSMRollout (fwd)', 'ours fast (fwd)'):.2f} "
        "(target >= 1.3)"
    )
    print(
        f"online monitor (RiskMonitor, use_world_features=False), batch 1 x {N} candidates, "
        f"K={cfg.history_len}: "
        f"{ms('monitor')} per frame (target <= 20 ms); the bare bound over its {N} rows: "
        f"{ms('bound, monitor rows')}"
    )
    if args.bf16:
        with torch.no_grad():
            fp32 = model(td_all.clone(False)).get(keys.RISK_LOGIT)
            with torch.autocast(device.type, dtype=torch.bfloat16):
                bf16 = model(td_all.clone(False)).get(keys.RISK_LOGIT)
        print(
            f"bf16 vs fp32 risk logits: max |diff| {(bf16.float() - fp32).abs().max():.3g} "
            f"(fp32 logits span {fp32.min():.2f} .. {fp32.max():.2f})"
        )


if __name__ == "__main__":
    main()

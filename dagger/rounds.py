"""The DAgger loop: each round drive the current bundle, let the expert label every state it visits, aggregate
with the earlier data, retrain from the last weights, export, and judge the new bundle on the held-out suite.

Round 0 is the starting run (trained on the expert's own data, β = 1): it is exported and judged like every
later round. Round k (1..N) collects ``frames_per_round`` frames with ``edge-collect --driver`` at the
schedule's β_k, from route seed ``seed + k`` (new routes every round, in the collection towns), under the
chosen perturbations; trains on the aggregate of the starting data and every round's data so far, warm
started from round k-1's run; exports int8 (as ``make demo``); and runs the suite under the same
perturbations. The loop stops after N rounds, or when the suite's score (success rate, then mean driving
score) has not beaten the best round's for ``patience`` rounds.

Everything a round makes stays under ``DIR/round-K/`` (``data``, ``train-data``, ``run``, ``bundle``,
``eval``); ``DIR/rounds.json`` is rewritten after every step, so an interrupted loop resumes (``resume``)
from the first step whose output is missing.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from edgebc.runtime.atomic import atomic_write_json, atomic_write_text
from edgebc.runtime.errors import EdgeBCError
from edgebc.runtime.outputs import OutputKind
from edgebc.runtime.tables import markdown_table

from .schedule import SCHEDULES, beta_for

FORMAT = "edgebc.dagger"
FORMAT_VERSION = 1
ROUNDS = "rounds.json"
#: How ``edge-dagger --out`` recognises an earlier DAgger folder it may replace or resume.
DAGGER_OUTPUT = OutputKind("DAgger folder", ROUNDS, FORMAT)
#: Suite figures kept per round (from edge-run's aggregate).
SCORES = ("success_rate_pct", "driving_score_mean", "completion_mean_pct", "collisions_per_km",
          "infractions_per_km", "km_driven", "terminations")


class DaggerError(EdgeBCError):
    """edge-dagger cannot start or go on as asked (bad options, a folder that does not match --resume)."""


@dataclass
class DaggerConfig:
    """Everything that decides a DAgger run's results; saved in rounds.json (``--resume`` must match it)."""

    run: str                         # the starting run folder (edge-train)
    data: str                        # the dataset it was trained on (the expert's, β = 1)
    rounds: int = 3
    beta_schedule: str = "linear"
    beta_decay: float = 0.5          # exp schedule: β_k = decay^k
    patience: int = 2                # rounds without a better suite score before stopping
    frames_per_round: int = 5000
    town_seeds: str = "0-9"          # collection towns (never the suite's)
    dart_prob: float = 0.0           # DART on the expert's steps of a round
    #: What the labelling expert yields from (edge-collect --expert-sees): the true actors (the privileged teacher,
    #: DAgger's textbook setting) or the perceived tracks, the teacher the shipped perceived recipe is trained on.
    expert_sees: str = "truth"
    seed: int = 0                    # round k drives routes of seed seed + k
    noise: str | None = None
    localizer: str | None = None
    dynamics: str | None = None
    latency_from: str | None = None
    scenario: str | None = None      # collection and suite scenarios (edge-collect/edge-run --scenario)
    traffic: str | None = None       # background actors of both
    yield_cue: str | None = None     # None: perceived when there are actors, else oracle (as edge-collect/edge-run)
    perception: str | None = None    # perception preset or file (None: camera where it is needed)
    epochs: int | None = None        # per round (None: the starting run's)
    lr: float | None = None          # per round (None: the starting run's)
    threads: int | None = None       # training threads
    int8: bool = True
    calib_size: int = 300
    min_agreement: float = 0.99      # edge-export's parity threshold for each round's bundle
    suite: str | None = None         # a saved suite file; else the default held-out suite below
    routes: int = 20
    suite_town_seed: int = 1000
    routes_per_town: int = 10
    latency_ms: float | None = None  # in-loop latency in the suite (None: each bundle's median measured)
    maps: bool = False               # edge-run's per-episode maps
    workers: int = 1
    trusted_keys: list[str] | None = None
    allow_native: bool = False

    def validate(self) -> None:
        if self.rounds < 1:
            raise DaggerError(f"--rounds must be >= 1, got {self.rounds}")
        from edgebc.simharness.drivers.yielding import EXPERT_SEES

        if self.expert_sees not in EXPERT_SEES:
            raise DaggerError(f"--expert-sees must be one of {', '.join(EXPERT_SEES)}, got {self.expert_sees!r}")
        if self.beta_schedule not in SCHEDULES:
            raise DaggerError(f"--beta-schedule must be one of {', '.join(SCHEDULES)}, got {self.beta_schedule!r}")
        if not 0 < self.beta_decay < 1:
            raise DaggerError(f"--beta-decay must be within (0, 1), got {self.beta_decay}")
        if self.patience < 1 or self.frames_per_round < 1 or self.routes < 1 or self.workers < 1:
            raise DaggerError("--patience, --frames-per-round, --routes and --workers must be >= 1")
        for flag, path in (("RUN", Path(self.run) / "policy.pt"), ("--data", Path(self.data) / "labels.csv")):
            if not path.is_file():
                raise DaggerError(f"{flag} {path.parent}: no {path.name} there (give an edge-train run folder and "
                                  "the edge-collect dataset it was trained on)")

    def to_dict(self) -> dict:
        return asdict(self)


def betas(cfg: DaggerConfig) -> list[float]:
    return [beta_for(k, cfg.rounds, cfg.beta_schedule, cfg.beta_decay) for k in range(cfg.rounds + 1)]


def _score(rec: dict) -> tuple[float, float]:
    return (rec["scores"]["success_rate_pct"], rec["scores"]["driving_score_mean"])


# ---- the steps of one round ------------------------------------------------------------------


def _collect(cfg: DaggerConfig, k: int, beta: float, driver: Path, out: Path) -> dict:
    from edgebc.simharness.collect import collect, parse_town_seeds

    return collect(
        str(out), frames=cfg.frames_per_round, town_seeds=parse_town_seeds(cfg.town_seeds), dart_prob=cfg.dart_prob,
        workers=cfg.workers, seed=cfg.seed + k, noise=cfg.noise, localizer=cfg.localizer, dynamics=cfg.dynamics,
        latency_from=cfg.latency_from, scenario=cfg.scenario, traffic=cfg.traffic, yield_cue=cfg.yield_cue,
        perception=cfg.perception, expert_sees=cfg.expert_sees, driver=str(driver), beta=beta,
        trusted_keys=cfg.trusted_keys,
        allow_native=cfg.allow_native, show_progress=True,
    )


def _train(cfg: DaggerConfig, data: Path, init: Path, out: Path) -> None:
    from edgebc.bc.train import TrainConfig, TrainError, train

    try:
        tc = TrainConfig.from_dict(json.loads((Path(cfg.run) / "config.json").read_text()))
    except (OSError, ValueError, TypeError) as e:
        raise DaggerError(f"{cfg.run}/config.json is not a readable edge-train config ({e})") from None
    tc.init, tc.weights = str(init), None
    tc.epochs = cfg.epochs if cfg.epochs is not None else tc.epochs
    tc.lr = cfg.lr if cfg.lr is not None else tc.lr
    tc.threads = cfg.threads if cfg.threads is not None else tc.threads
    if tc.epochs < 1:
        raise TrainError("--epochs must be >= 1 for a DAgger round")
    train(tc, data, out)


def _export(cfg: DaggerConfig, run: Path, calib: Path, out: Path) -> None:
    from edgebc.export.bundle import export_bundle

    export_bundle(run, out, int8=cfg.int8, calib=calib if cfg.int8 else None, calib_size=cfg.calib_size,
                  min_agreement=cfg.min_agreement, name=f"dagger-{out.parent.name}")


def _suite(cfg: DaggerConfig):
    from edgebc.simharness.judge.suite import Suite, default_suite

    if cfg.suite:
        return Suite.load(cfg.suite)
    from edgebc.simharness.perturb import load_perception

    return default_suite(cfg.routes, cfg.suite_town_seed, cfg.routes_per_town, scenarios=cfg.scenario,
                         traffic=cfg.traffic, yield_cue=cfg.yield_cue,
                         perception=load_perception(cfg.perception, needed=False)[0])


def _evaluate(cfg: DaggerConfig, bundle: Path, out: Path) -> dict:
    """edge-run's library function on the suite, under the round's perturbations, at the bundle's latency."""
    from edgebc.runtime import load
    from edgebc.simharness.judge.evaluate import RunConfig, evaluate, median_latency_ms
    from edgebc.simharness.perturb import load_dynamics, load_latency_replay, load_noise

    noise, noise_name = load_noise(cfg.noise, cfg.localizer)
    dyn, dyn_name = load_dynamics(cfg.dynamics)
    replay = load_latency_replay(cfg.latency_from) if cfg.latency_from else None
    policy = load(bundle, threads=1, trusted_keys=cfg.trusted_keys, allow_native=cfg.allow_native)
    if cfg.latency_ms is not None:
        latency, source = cfg.latency_ms, "fixed (--latency-ms)"
    elif replay is not None:
        latency, source = replay.summary()["p50_ms"], f"replayed per frame from {replay.source}"
    else:
        latency, source = median_latency_ms(policy), "median measured at startup"
    suite = _suite(cfg)
    rc = RunConfig(
        bundle=str(bundle.resolve()), latency_ms=float(latency), latency_source=source, threads=1,
        plots=cfg.maps, suite=cfg.suite or suite.name, trusted_keys=cfg.trusted_keys, allow_native=cfg.allow_native,
        bundle_provenance=policy.provenance(), noise=noise_name, noise_model=noise.to_dict() if noise else {},
        dynamics=dyn_name, dynamics_model=dyn.to_dict() if dyn else {},
        latency_from=replay.source if replay else None, latency_replay=replay.summary() if replay else {},
    )
    del policy
    results = evaluate(suite, rc, out, workers=cfg.workers)
    agg = results["aggregate"]
    return {k: agg.get(k) for k in SCORES} | {"latency_ms": float(latency), "episodes": agg["episodes"]}


# ---- the loop --------------------------------------------------------------------------------


def _fresh_state(cfg: DaggerConfig) -> dict:
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "config": cfg.to_dict(), "betas": betas(cfg),
            "rounds": [], "best_round": None, "stopped": None}


def _load_state(out: Path, cfg: DaggerConfig) -> dict:
    path = out / ROUNDS
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DaggerError(f"--resume: {path} is not readable ({e}); start again without --resume") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise DaggerError(f"--resume: {path} is not an edge-dagger {ROUNDS}")
    saved = state.get("config", {})
    # rounds and patience may grow on resume (go on for longer); everything else decides the data
    # the parity threshold only decides whether a bundle is accepted, never what it holds
    free = ("rounds", "patience", "workers", "threads", "min_agreement")
    # a field added since a folder was written reads as its default there (what that folder was run with)
    differ = [f.name for f in fields(DaggerConfig) if f.name not in free
              and saved.get(f.name, f.default) != getattr(cfg, f.name)]
    if differ:
        raise DaggerError(f"--resume: {out} was started with other settings ({', '.join(differ)} differ); "
                          "give the same options or a new --out")
    state["config"], state["betas"] = cfg.to_dict(), betas(cfg)
    if [r["beta"] for r in state["rounds"]] != state["betas"][: len(state["rounds"])]:
        raise DaggerError(f"--resume: {out}'s finished rounds used other β values than --rounds {cfg.rounds} gives")
    state["stopped"] = None
    return state


def _save(out: Path, state: dict) -> None:
    atomic_write_json(out / ROUNDS, state)
    if state["rounds"]:
        atomic_write_text(out / "rounds.md", rounds_markdown(state))
        plot_rounds(state, out / "rounds.png")


def run_dagger(cfg: DaggerConfig, out, *, resume: bool = False, log=print) -> dict:
    """Run (or, with ``resume``, go on with) the DAgger loop into ``out``; returns the rounds.json state."""
    from edgebc.runtime.cli import progress

    cfg.validate()
    out = Path(out)
    if resume and (out / ROUNDS).is_file():
        state = _load_state(out, cfg)
    else:
        if out.exists():  # check_output_dir allowed it: empty, an earlier DAgger folder, or --force
            shutil.rmtree(out)
        out.mkdir(parents=True)
        state = _fresh_state(cfg)
    _save(out, state)
    bs = state["betas"]
    bar = progress(total=cfg.rounds + 1, desc="edge-dagger", unit="round")
    bar.update(len(state["rounds"]))
    try:
        for k in range(len(state["rounds"]), cfg.rounds + 1):
            if _stale(state) >= cfg.patience:
                state["stopped"] = f"patience: no better suite score for {cfg.patience} round(s)"
                break
            rec = _round(cfg, out, k, bs[k], state, bar, log)
            state["rounds"].append(rec)
            best = state["best_round"]
            if best is None or _score(rec) > _score(state["rounds"][best]):
                state["best_round"] = k
            _save(out, state)
            s = rec["scores"]
            log(f"edge-dagger: round {k} (beta {bs[k]:g}): success {s['success_rate_pct']:.1f} %, driving score "
                f"{s['driving_score_mean']:.1f} on {s['episodes']} routes")
            bar.update(1)
        else:
            state["stopped"] = f"rounds: all {cfg.rounds} done"
        if state["stopped"] is None:
            state["stopped"] = f"patience: no better suite score for {cfg.patience} round(s)"
    finally:
        bar.close()
    _save(out, state)
    return state


def _stale(state: dict) -> int:
    """Rounds since the best one."""
    if state["best_round"] is None:
        return 0
    return len(state["rounds"]) - 1 - state["best_round"]


def _round(cfg: DaggerConfig, out: Path, k: int, beta: float, state: dict, bar, log) -> dict:
    d = out / f"round-{k}"
    d.mkdir(exist_ok=True)
    rec: dict = {"round": k, "beta": beta}
    if k == 0:
        run, train_data = Path(cfg.run), Path(cfg.data)
        rec |= {"data": str(train_data.resolve()), "run": str(run.resolve()), "train_data": str(train_data.resolve())}
        meta = json.loads((train_data / "meta.json").read_text()) if (train_data / "meta.json").is_file() else {}
        rec |= {"frames_new": meta.get("frames"), "frames_total": meta.get("frames"), "policy_share": 0.0}
    else:
        prev = state["rounds"][-1]
        data, train_data, run = d / "data", d / "train-data", d / "run"
        if not (data / "meta.json").is_file():
            bar.set_postfix_str(f"round {k}: collect (beta {beta:g})")
            _collect(cfg, k, beta, Path(prev["bundle"]), data)
        meta = json.loads((data / "meta.json").read_text())
        drv = meta.get("driver", {})
        rec |= {"data": str(data), "frames_new": meta["frames"], "policy_share": drv.get("policy_share"),
                "policy_agreement": drv.get("policy_agreement"), "collect_terminations": meta.get("terminations")}
        if not (train_data / "meta.json").is_file():
            bar.set_postfix_str(f"round {k}: aggregate")
            from .aggregate import aggregate

            parts = [cfg.data, *(r["data"] for r in state["rounds"][1:]), data]
            aggregate(parts, train_data, extra_meta={"dagger_round": k})
        rec["frames_total"] = json.loads((train_data / "meta.json").read_text())["frames"]
        rec["train_data"] = str(train_data)
        if not (run / "policy.pt").is_file():
            bar.set_postfix_str(f"round {k}: train (warm start from round {k - 1})")
            _train(cfg, train_data, Path(prev["run"]), run)
        m = json.loads((run / "metrics.json").read_text())  # also when a resumed round trained before
        rec["train"] = {"epochs_run": m["epochs_run"], "test_accuracy": m["test"]["accuracy"],
                        "wall_time_s": m["wall_time_s"]}
        rec["run"] = str(run)
    bundle = d / "bundle"
    if not (bundle / "manifest.json").is_file():
        bar.set_postfix_str(f"round {k}: export")
        _export(cfg, Path(rec["run"]), Path(rec["train_data"]), bundle)
    m = json.loads((bundle / "manifest.json").read_text())
    parity = {c: v["agreement"] for c, v in m["parity"]["checks"].items()}
    rec["export"] = {"precision": m["precision"], "parity": parity}
    rec["bundle"] = str(bundle)
    ev = d / "eval"
    if not (ev / "results.json").is_file():
        bar.set_postfix_str(f"round {k}: evaluate")
        _evaluate(cfg, bundle, ev)
    agg = json.loads((ev / "results.json").read_text())
    rec["eval"] = str(ev)
    rec["scores"] = {k_: agg["aggregate"].get(k_) for k_ in SCORES} | {
        "episodes": agg["aggregate"]["episodes"], "latency_ms": agg["config"]["latency_ms"]}
    atomic_write_json(d / "round.json", rec)
    return rec


# ---- reports -----------------------------------------------------------------------------------


def rounds_markdown(state: dict) -> str:
    cfg = state["config"]
    rows = []
    for r in state["rounds"]:
        s = r["scores"]
        share = r.get("policy_share")
        rows.append((r["round"], f"{r['beta']:.3g}", f"{r['frames_new']:,}" if r.get("frames_new") else "-",
                     f"{100 * share:.0f} %" if share is not None else "-", f"{r['frames_total']:,}",
                     f"{s['success_rate_pct']:.1f} %", f"{s['driving_score_mean']:.1f}",
                     f"{s['completion_mean_pct']:.1f} %",
                     "-" if s.get("collisions_per_km") is None else f"{s['collisions_per_km']:.2f}",
                     "-" if s.get("infractions_per_km") is None else f"{s['infractions_per_km']:.2f}"))
    pert = ", ".join(f"{k} {cfg[k]}" for k in ("noise", "localizer", "dynamics", "latency_from") if cfg.get(k))
    suite = cfg["suite"] or f"{cfg['routes']} held-out routes from town {cfg['suite_town_seed']}"
    head = (f"# DAgger: {len(state['rounds']) - 1} round(s) from {cfg['run']}\n\n"
            f"β schedule {cfg['beta_schedule']}, {cfg['frames_per_round']:,} frames per round, "
            f"perturbations: {pert or 'none'}; suite: {suite}.\n\n")
    table = markdown_table(("round", "β", "new frames", "policy drove", "frames total", "success", "driving score",
                            "completion", "collisions/km", "infractions/km"), rows, align="rrrrrrrrrr")
    tail = f"\n\nbest round: {state['best_round']}" + (f"; stopped: {state['stopped']}" if state.get("stopped") else "")
    return head + table + tail + "\n"


def plot_rounds(state: dict, path) -> None:
    """Success rate and mean driving score per round."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from edgebc.runtime.atomic import atomic_write_bytes

    ks = [r["round"] for r in state["rounds"]]
    fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=110)
    ax.plot(ks, [r["scores"]["success_rate_pct"] for r in state["rounds"]], "o-", label="success %")
    ax.plot(ks, [r["scores"]["driving_score_mean"] for r in state["rounds"]], "s--", label="driving score")
    ax.set_xlabel("DAgger round (0 = starting run)")
    ax.set_ylim(0, 105)
    ax.set_xticks(ks, [f"{r['round']}\nβ {r['beta']:.3g}" for r in state["rounds"]])
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    cfg = state["config"]
    ax.set_title(f"noise {cfg.get('noise') or 'none'} ({cfg.get('localizer') or 'raw'}), β {cfg['beta_schedule']}",
                 fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


__all__ = ["DaggerConfig", "DaggerError", "DAGGER_OUTPUT", "run_dagger", "rounds_markdown", "betas"]

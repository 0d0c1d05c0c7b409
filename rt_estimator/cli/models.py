"""``train``, ``evaluate`` and ``paper-eval``: models from recordings, and honest numbers."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from .common import Sub, non_negative, non_negative_int, number, positive, positive_int

_fraction = number(float, ge=0)


def _rank(text: str) -> int | str:
    """``--rank``: auto, or a whole number ≥ 0."""
    return "auto" if text.strip().lower() == "auto" else non_negative_int(text)


_rank.__name__ = "rank"


def add_train(sub: Sub) -> None:
    p = sub.add_parser(
        "train",
        help="fit a model on recordings (MCAP or data.npy); held-out segments score it",
        description="Read recordings as the daemon would (intake, per-pouch calibration, "
        "heater lookup), cut them into segments at gaps and heater cycles, hold out a seeded "
        "test and validation split by segment, stream the ridge system over the training "
        "segments, choose β (and any comma-separated hyper-parameters) on validation, score "
        "on the test segments and write the model with its provenance and metrics.",
    )

    _train_arguments(p)
    p.set_defaults(handler=_train)


_HYPER = ("variant", "units", "scale", "heater", "heater_scale", "direct_input", "alpha", "lam",
          "tau", "leak", "spectral_radius", "input_scaling", "degree", "bias")  # fmt: skip


def _candidates(args: argparse.Namespace) -> tuple[list, float | None]:
    """What ``train`` tries, and for how long: the built-in search when no hyper-parameter is
    given (``--units`` only sizes it), else the grid the flags spell out."""
    from ..offline.grid import DEFAULT_BUDGET_S, Grid
    from ..offline.training import candidate_grid

    given = {n: getattr(args, n) for n in _HYPER if getattr(args, n) is not None}
    if set(given) <= {"units"} and "," not in given.get("units", ""):
        from ..offline.search import default_candidates

        n_units = int(given.get("units", Grid().units))
        budget = args.budget if args.budget is not None else DEFAULT_BUDGET_S
        return default_candidates(n_units=n_units, seed=args.seed), budget
    grid = Grid(**given, seed=args.seed)
    return candidate_grid(grid, budgeted=args.budget is not None), args.budget


def _train_arguments(p: argparse.ArgumentParser) -> None:
    from ..offline.grid import DEFAULT_BUDGET_S, TOLERANCE, Grid

    p.add_argument("files", nargs="+", type=Path, help="MCAP recordings, directories, or data.npy")
    p.add_argument("-o", "--output", type=Path, required=True, help="model file to write (.npz)")
    p.add_argument("--horizons", default="1,30,60,120", help="frames ahead")
    p.add_argument(
        "--variant",
        help="physres, esn, leaky-physres, a comma list of them, or all; with no "
        "hyper-parameter given, train runs its built-in search of leaky-physres and esn "
        "candidates under --budget (docs/training.md)",
    )
    p.add_argument(
        "--budget",
        type=float,
        metavar="SECONDS",
        help="bound the search: try candidates in passes while time is left (default: "
        f"{DEFAULT_BUDGET_S:g} for the built-in search; every candidate in one pass for a grid)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the reservoir weights")
    p.add_argument(
        "--washout", type=non_negative_int, default=100, help="frames left out after a restart"
    )
    p.add_argument(
        "--rank",
        type=_rank,
        default="auto",
        help="reduced-rank readout, fewer multiply-adds per frame: a rank, 0 for the full "
        "readout, or auto: the smallest within 0.5 %% of the full one on validation, for "
        "the built-in search and grids alike",
    )
    p.add_argument(
        "--tolerance",
        type=_fraction,
        default=TOLERANCE,
        metavar="FRACTION",
        help="validation scores within this fraction of the best are tied, and the cheapest "
        "to serve of them wins (its modelled µs per pouch-frame); 0: the best score alone",
    )
    d = Grid()
    g = p.add_argument_group(
        "hyper-parameters (any of these, or --variant, trains that grid instead of the "
        f"built-in search, --variant {d.variant} unless given; a comma list tries each; "
        "'esn:1/300' gives the ESN 1, the others 300)"
    )

    def hyper(flag: str, help: str) -> None:
        dest = flag[2:].replace("-", "_")
        g.add_argument(flag, help=f"{help} (grid default: {getattr(d, dest)})")

    hyper("--units", "reservoir size N; alone, sizes the built-in search")
    hyper("--scale", "input scale, mm per unit of input")
    hyper("--heater", "heater state as an input: on, off")
    hyper("--heater-scale", "the heater input is level / this")
    hyper("--direct-input", "readout of [x, u, 1]: on, off")
    hyper("--alpha", "physres, leaky-physres: sigmoid scaling α")
    hyper("--lam", "physres, leaky-physres: latency λ")
    hyper("--tau", "state delay τ")
    hyper("--leak", "esn, leaky-physres: leak rate")
    hyper("--spectral-radius", "esn: ρ of W")
    hyper("--input-scaling", "esn: W_in range ±s")
    hyper("--degree", "esn: inputs per unit, = units for a dense W")
    hyper("--bias", "esn: bias range ±b")
    s = p.add_argument_group(
        "split (by segment: heater cycles, or every heating when a recording has too few "
        "cycles; cut at gaps)"
    )
    s.add_argument("--test-fraction", type=_fraction, default=0.2, help="held out for the test")
    s.add_argument("--val-fraction", type=_fraction, default=0.1, help="to choose β and more")
    s.add_argument("--split-seed", type=int, default=0, help="seed of the split")
    p.add_argument("--config", type=Path, help="estimator TOML (pose_frames, gap_frames, …)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    c = p.add_argument_group(
        "cluster (Dask distributed, the [cluster] extra; the model is the one a single "
        "process writes: docs/training.md)"
    )
    where = c.add_mutually_exclusive_group()
    where.add_argument("--workers", type=positive_int, metavar="N",
                       help="run the passes on N worker processes of this machine "
                       "(default: this process alone)")  # fmt: skip
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run them on the Dask cluster at ADDRESS (tcp://host:8786, "
                       "tls://…); workers read the recordings at the paths given")  # fmt: skip
    c.add_argument("--shard-minutes", type=positive, metavar="MIN", default=30.0,
                   help="minutes of recording per shard; the model depends on it, not on "
                   "the workers")  # fmt: skip


def _cluster(args: argparse.Namespace) -> contextlib.AbstractContextManager:
    """The Dask cluster ``--workers``/``--scheduler`` ask for, or none (no Dask imported)."""
    if args.workers is None and args.scheduler is None:
        return contextlib.nullcontext()
    from ..offline.distributed import Cluster

    return Cluster(workers=args.workers, scheduler=args.scheduler)


def _train(args: argparse.Namespace) -> int:
    """Fit, score on the held-out segments, write the model."""
    import msgspec

    from ..core.model import check_spec, save_model
    from ..estimation.config import load_config
    from ..offline.evaluation import ArxFit, evaluate, format_table
    from ..offline.segments import read_segments
    from ..offline.training import Split, TooFewSegments, TrainResult, format_search, train

    horizons = [int(h) for h in args.horizons.split(",")]
    config = load_config(args.config)
    split = Split(seed=args.split_seed, test=args.test_fraction, val=args.val_fraction)
    candidates, budget = _candidates(args)
    for c in candidates:  # a model that no daemon would load is refused before training
        check_spec(c.spec, len(horizons))

    def run(split: Split, cluster: object) -> tuple[TrainResult, ArxFit]:
        arx = ArxFit(horizons, args.washout)
        result = train(args.files, candidates, horizons=horizons, washout=args.washout,
                       split=split, config=config, progress=not args.quiet, budget_s=budget,
                       arx=arx, rank=args.rank, truth=False, tolerance=args.tolerance,
                       shard_s=args.shard_minutes * 60, cluster=cluster)  # fmt: skip
        return result, arx

    with _cluster(args) as cluster:
        try:
            result, arx = run(split, cluster)
        except TooFewSegments as e:  # a short recording: a few heatings of one cycle
            print(f"{e}: cutting segments at every heating instead", file=sys.stderr)
            split = msgspec.structs.replace(split, by="heating")
            result, arx = run(split, cluster)
    model = result.model
    arx_score = arx.result().fitted_on["val_score"] if all(arx.frames.values()) else None
    print(format_search(result, arx_score))
    for line in result.warnings:
        print(f"warning: {line}", file=sys.stderr)
    tests = (
        seg
        for src in args.files
        for seg in read_segments(src, config=config, fps=model.fps, cut=split.by)
        if split.role(seg) == "test"
    )
    report = evaluate(
        {model.spec.variant: model},
        tests,
        progress=not args.quiet,
        arx=arx.result(fitted_on="the model's training and validation segments")
        if all(arx.frames.values())
        else None,  # segments too short for its washout and horizons: no ARX column
    )
    # Per-segment errors are for plots (evaluate --json): in the file they would outweigh the
    # weights, one row per heating.
    summary = msgspec.structs.replace(report, per_segment={})
    model = model.replace(metrics={"test": msgspec.to_builtins(summary)})
    save_model(args.output, model)
    print(format_table(report, title=f"held-out segments ({report.frames} frames)"))
    rank = f", readout rank {model.readout_rank}" if model.readout_rank else ""
    n = len(result.warnings)
    said = f"; {n} warning{'s' * (n > 1)} (above, and in its provenance)" if n else ""
    print(f"{args.output}: model {model.model_id}, {model.spec.variant} N={model.spec.n_units}"
          f"{rank}, trained on {model.provenance['frames'].get('train', 0)} frames"
          f"{said}")  # fmt: skip
    return 0


def add_evaluate(sub: Sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="the causal protocol: a model (and baselines) vs persistence, per horizon",
        description="Run MODEL (and each --baseline model) forward over the recordings as the "
        "daemon would, and score each horizon on the same frames against the measured frames "
        "and, on twin data, the truth (with the noise floor), beside persistence.",
    )
    p.add_argument("model", type=Path, help="model file (.npz)")
    p.add_argument("files", nargs="+", type=Path, help="MCAP recordings, directories, data.npy")
    p.add_argument("--baseline", action="append", type=Path, metavar="MODEL",
                   help="another model scored beside it, e.g. an ESN (repeatable)")  # fmt: skip
    p.add_argument("--arx-train", action="append", type=Path, metavar="FILE",
                   help="fit the ARX baseline on this recording's training and validation "
                   "segments (the model's own split) and score it beside (repeatable)")  # fmt: skip
    p.add_argument("--truth", type=Path, metavar="FILE",
                   help="score against this independent truth instead of a twin's: rows of "
                   "t_ns, pouch, height_mm or volume_ul, as .csv, .npy or .npz "
                   "(docs/training.md)")  # fmt: skip
    p.add_argument("--truth-gap", type=positive, default=100.0, metavar="MS",
                   help="a frame between two truth rows at most this far apart takes their "
                   "linear interpolation; otherwise the row within half a frame of it, if "
                   "any; frames without truth are left out of every score")  # fmt: skip
    p.add_argument("--json", type=Path, help="write the full report here")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write Fig. 4/5/7-like PNGs here")
    p.add_argument("--floor", type=non_negative, default=20.0, help="µL below which Eq. 10 skips")
    p.add_argument("--config", type=Path, help="estimator TOML (pose_frames, gap_frames, …)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    p.set_defaults(handler=_evaluate)


def _named(loaded: list[tuple[Path, object]]) -> dict[str, object]:
    """Each model under its variant's name; where variants repeat (the shipped model and the
    ESN baseline are both ESNs), under its file's name; a name still taken gets a number."""
    variants = [m.spec.variant for _, m in loaded]
    out: dict[str, object] = {}
    for (path, m), v in zip(loaded, variants, strict=True):
        name = v if variants.count(v) == 1 else Path(path).stem
        base, k = name, 2
        while name in out:
            name, k = f"{base}-{k}", k + 1
        out[name] = m
    return out


def _evaluate(args: argparse.Namespace) -> int:
    import msgspec

    from ..core.model import load_model
    from ..estimation.config import load_config
    from ..offline.evaluation import evaluate, fit_arx, format_table
    from ..offline.segments import read_segments
    from ..offline.training import Split
    from ..offline.truth import load_truth

    main = load_model(args.model)
    loaded = [(args.model, main), *((p, load_model(p)) for p in args.baseline or [])]
    models = _named(loaded)
    config = load_config(args.config)
    arx = None
    if getattr(args, "arx_train", None):
        recorded = main.provenance.get("split", {})
        split = Split(**{k: recorded[k] for k in ("seed", "test", "val", "by") if k in recorded})
        arx = fit_arx(args.arx_train, split=split, horizons=main.horizons,
                      washout=main.washout, config=config, fps=main.fps)  # fmt: skip
    truth = load_truth(args.truth, main.geometry) if args.truth else None
    for line in main.provenance.get("warnings", []):
        print(f"warning: {args.model} was trained with a warning: {line}", file=sys.stderr)
    segments = (
        seg
        for src in args.files
        for seg in read_segments(src, config=config, fps=main.fps, cut="none", truth=truth is None)
    )
    if truth is not None:
        segments = truth.attach(segments, round(args.truth_gap * 1e6), round(0.5e9 / main.fps))
    report, tr = evaluate(
        models, segments, floor_ul=args.floor, progress=not args.quiet, trace=True, arx=arx
    )
    if truth is not None:
        truth.check_named()
    if not report.frames:
        print("error: no frames to evaluate", file=sys.stderr)
        return 1
    if truth is not None:
        print(truth.describe())
        if not truth.matched:
            lo, hi = truth.span_ns()
            print(f"error: {args.truth}: no frame of the recordings is within its rows "
                  f"(rows {lo}–{hi} ns; frames {truth.frames_ns[0]}–{truth.frames_ns[1]} ns): "
                  f"t_ns must be on the capture's clock", file=sys.stderr)  # fmt: skip
            return 1
    print(format_table(report, title=f"causal protocol: {', '.join(map(str, args.files))}"))
    if args.json:
        Path(args.json).write_bytes(msgspec.json.format(msgspec.json.encode(report)))
        print(f"{args.json}: written")
    if args.plots:
        from ..viz.plots import plot_evaluation

        for path in plot_evaluation(report, tr, args.plots):
            print(f"{path}: written")
    return 0


def add_paper_eval(sub: Sub) -> None:
    p = sub.add_parser(
        "paper-eval",
        help="the paper's offline protocol on a (416, 19588, 16) array, then the causal one",
        description="Reproduce tatung/liquidpouch_reservoir's script exactly (pruned list, NaN "
        "to 0, seed 42, permutation, Fortran-order flattening, half shift, experiment index as "
        "reservoir time, pinv readout on 70 %), then the causal protocol on the same data.",
    )
    p.add_argument("data", type=Path, help="data.npy (rt-estimator dataset -o data.npy)")
    p.add_argument("--units", type=positive_int, default=1000, help="reservoir size (as published)")
    p.add_argument(
        "--block-rows", type=positive_int, default=8192, help="rows of W_in drawn at a time"
    )
    p.add_argument("--no-causal", action="store_true", help="only the paper's protocol")
    p.add_argument("--causal-units", type=positive_int, default=1000, help="causal model's N")
    p.add_argument("--causal-scale", type=positive, default=300.0, help="its input scale, mm")
    p.add_argument("--causal-heater-scale", type=positive, default=10.0, help="its heater's")
    p.add_argument("--json", type=Path, help="write both results here")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")

    p.set_defaults(handler=_paper_eval)


def _paper_eval(args: argparse.Namespace) -> int:
    """The paper's numbers, then the causal ones for the same data."""
    import resource

    import msgspec

    from ..core.reservoir import ReservoirSpec
    from ..offline.evaluation import format_table
    from ..offline.paper import causal_on_paper_data, paper_protocol
    from ..offline.training import Candidate
    from ..plant.dataset import load_paper_data

    data, dropped, _ = load_paper_data(args.data)
    result = paper_protocol(data, n_units=args.units, dropped=dropped, block_rows=args.block_rows)
    n = result.nrmse
    print(
        f"paper protocol ({result.experiments} experiments: {result.train} train, "
        f"{result.test} test; N = {result.n_units}; W_in {result.inputs} × {result.n_units}, "
        f"drawn in blocks, {result.w_in_bytes / 2**30:.1f} GiB at once):"
    )
    print(f"  NRMSE mean {n['mean']:.5f}  std {n['std']:.5f}  median {n['median']:.6f}   "
          f"(paper: 0.00413, median 0.000159)")  # fmt: skip
    print(f"  median volume error {result.volume_ape['median']:.4f} %   (paper: 0.016 %)")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  {result.seconds:.1f} s, peak RSS {rss:.0f} MiB")
    out = {"paper": msgspec.to_builtins(result)}
    if not args.no_causal:
        spec = ReservoirSpec(n_units=args.causal_units)
        cand = Candidate(spec, scale_mm=args.causal_scale, heater_scale=args.causal_heater_scale)
        report = causal_on_paper_data(args.data, cand, progress=not args.quiet)
        title = ("causal protocol on the same data (the paper's test experiments; horizons in its "
                 "frames, which are resampled: the seconds are nominal):")  # fmt: skip
        print(format_table(report, title=title))
        print(
            "They differ because the paper's target overlaps its input and the reservoir's time "
            "is the experiment index, while the causal protocol predicts each frame H ahead "
            "from past frames only."
        )
        out["causal"] = msgspec.to_builtins(report)
    if args.json:
        Path(args.json).write_bytes(msgspec.json.format(msgspec.json.encode(out)))
    return 0

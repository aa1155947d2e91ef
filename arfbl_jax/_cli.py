"""The ``arfbl-jax`` command line."""

import argparse
import os
import sys


def _simulate(args):
    from .core._files import check_writable, write_netcdf
    from .experiments._experiment import Experiment
    from .sim._io import solution_dataset
    from .sim._simulate import Status

    exp = Experiment.load(args.config)
    if args.save_gp is not None and exp.model.kind != "gp":
        raise ValueError(f"--save-gp: the model is {exp.model.kind!r}, not a GP (model.kind = 'gp')")
    for path in filter(None, (args.out, args.save_gp)):
        check_writable(path)
    plant = exp.make_plant()
    if exp.model.kind == "gp":
        model, data, fit = exp.make_gp()
        if args.save_gp is not None:
            model.save(args.save_gp, data, fit)
            print(f"wrote {args.save_gp}: the GP model (gp.model_file accepts it)")
    else:
        model = exp.make_model(exp.make_arm())
    reference = exp.make_reference()
    controller = exp.build_controller(plant, model, reference)
    sol = exp.simulate(plant, controller, reference, throw=False)
    write_netcdf(solution_dataset(sol, exp), args.out)
    m, status = sol.metrics, Status(int(sol.status))
    print(
        f"wrote {args.out}: ss_rms = {float(m.ss_rms):.4g} rad, max ||e|| = {float(m.max_e):.4g} rad, "
        f"final rho = {float(m.final_rho):.4g}, status = {int(status)} ({status.message})"
    )
    limit = exp.rfbl_rho_limit() if exp.run.controller == "rfbl" else None
    if limit is not None and float(m.final_rho) > float(limit):
        print(
            f"warning: RFBL's final rho {float(m.final_rho):.4g} exceeds {float(limit):.4g}, the largest the "
            f"{exp.integrator.dt:g} s RK4 step integrates stably in the boundary layer (arfbl_jax.rfbl_rho_limit): "
            "these metrics are the step's; rerun with a smaller integrator.dt",
            file=sys.stderr,
        )
    return 0 if status == Status.SUCCESS else 3


def _animate(args):
    import tomllib

    import xarray as xr

    from .experiments._experiment import Experiment
    from .sim._animate import animate
    from .sim._io import solution_from_dataset

    try:
        with xr.open_dataset(args.run, engine="netcdf4") as f:
            ds = f.load()
    except (OSError, ValueError) as err:
        raise ValueError(f"{args.run}: cannot read the run ({err})") from None
    try:
        sol = solution_from_dataset(ds)
        if "config" not in ds.attrs:
            raise ValueError("it records no configuration")
        exp = Experiment.from_dict(tomllib.loads(ds.attrs["config"]))
    except ValueError as err:
        raise ValueError(f"{args.run}: {err}") from None
    title = args.title or f"{exp.plant.robot}, {exp.run.controller}"
    out = animate(sol, exp.make_plant(), args.out, fps=args.fps, speed=args.speed, title=title)
    print(f"wrote {out}: {exp.plant.robot} under {exp.run.controller}, {float(sol.ts[-1]):g} s")
    return 0


def _reproduce(args):
    from .core._process import cores
    from .experiments._reproduce import reproduce

    reproduce(args.out, jobs=(2 if cores() >= 2 else 1) if args.jobs is None else args.jobs)
    return 0


# XLA's CPU backend compiles a while loop it deems small (by the bytes its body
# accesses) as one function on one thread, with no runtime dispatch between the
# loop's operations; a threshold no loop reaches makes every loop so
# (docs/benchmarks.md, Dispatch).
FUSED_LOOPS = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={2**62}"


def _before_jax_starts(option: str) -> None:
    """Refuse ``option`` once JAX's backend has started: JAX reads its device count and
    XLA its flags only then."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise ValueError(f"{option}: JAX has already started in this process; run the command on its own")


def _cpu_devices(n: int) -> None:
    """Give this process ``n`` CPU devices."""
    import jax

    if n < 1:
        raise ValueError(f"--devices: need at least 1, got {n}")
    if n == 1:
        return
    _before_jax_starts("--devices")
    jax.config.update("jax_num_cpu_devices", n)


def _fused_loops() -> None:
    _before_jax_starts("--fused-loops")
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FUSED_LOOPS}".strip()


def _sweep(args):
    from jax._src import xla_bridge

    from .core._process import cores as core_count
    from .experiments._sweep import LapackError, SweepSpec, run_sweep

    cores = core_count()
    # No flags at the command line: the fastest safe setting for this machine
    # (docs/benchmarks.md, Cores and devices).  Not for main() called from Python, whose
    # process goes on with the devices it has.
    auto = (args.devices, args.jobs, args.fused_loops, args.shard) == (None, None, False, None)
    auto = auto and args.command_line and cores > 1 and not xla_bridge.backends_are_initialized()
    or_one = lambda n: 1 if n is None else n
    devices, jobs = (cores, 1) if auto else (or_one(args.devices), or_one(args.jobs))
    if devices > 1 and jobs > 1:
        raise ValueError("--devices: each of --jobs' processes runs on one core; use one or the other")
    _cpu_devices(devices)
    if args.fused_loops or auto:
        _fused_loops()
    if auto:
        print(f"sweep: {cores} CPU devices, one per core, fused loops (--devices 1: one device)", file=sys.stderr)
    spec = SweepSpec.load(args.spec)
    run = lambda jobs: run_sweep(spec, args.out, trajectories=args.trajectories, shard=args.shard, jobs=jobs)
    try:
        counts = run(jobs)
    except LapackError:
        if not auto:
            raise
        # Refused before its first chunk ran: the store is as it was.
        print(f"sweep: the program calls LAPACK; {cores} processes instead, one per core (--jobs)", file=sys.stderr)
        counts = run(cores)
    print(
        f"{args.out}: {counts['trajectories']} trajectories ({counts['already_done']} were done, "
        f"{counts['simulated']} simulated now)"
    )
    return 0


def _shard(text: str) -> tuple[int, int]:
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N (two integers, e.g. 3/8), got {text!r}") from None
    if not 0 <= k < n:
        raise argparse.ArgumentTypeError(f"need 0 <= K < N, got {text!r}")
    return k, n


def _report(args):
    from .experiments._report import report

    rows = report(args.store, args.out)
    print(f"wrote {args.out}/summary.md, summary.csv and plots ({len(rows)} rows)")
    return 0


def _tune(args):
    from .experiments._tune import TuneSpec, run_tune

    ev = run_tune(TuneSpec.load(args.spec), args.out)
    print(f"wrote {args.out}/: held-out {ev['objective']} cost, defaults {ev['default_cost']:.6g}")
    for method, m in ev["methods"].items():
        print(
            f"  {method}: {m['cost']:.6g} +- {m['cost_std']:.2g} over {len(m['runs'])} run(s), "
            f"{m['reduction']:.3f}x lower than the defaults (tracking {m['tracking_reduction']:.3f}x), "
            f"{m['trajectories']:.0f} trajectories"
        )
    if "tuned_vs_grid_best" in ev:
        print(
            f"  grid best {ev['grid_best_cost']:.6g} ({ev['grid_trajectories']} trajectories); gradient / grid best "
            f"{ev['tuned_vs_grid_best']:.4f} +- {ev['tuned_vs_grid_best_se']:.4f}"
        )
    return 0


def _train(args):
    import csv
    import dataclasses
    import io
    import json
    import math

    from .controllers._residual import save_policy
    from .core._files import check_writable, write_text
    from .experiments._learn import evaluate_policy, evolve_policy, train_policy
    from .experiments._tune import TuneError, TuneSpec, tune

    spec = TuneSpec.load(args.spec)
    out = check_writable(args.out, folder=True)
    flags = dict(
        steps=args.steps,
        learning_rate=args.learning_rate,
        check_every=args.check_every,
        patience=args.patience,
        es_population=args.es_population,
    )
    spec = dataclasses.replace(
        spec, learn=dataclasses.replace(spec.learn, **{k: v for k, v in flags.items() if v is not None})
    )
    t, learn, progress = spec.tune, spec.learn, args.command_line
    runs = {"policy": train_policy(spec, progress=progress)}
    save_policy(out / "policy.eqx", runs["policy"]["policy"])  # kept whatever a baseline does
    gains, failed = {}, {}
    if args.baselines:
        # The evolution strategy on the same weights with es_factor x the policy's trajectories.
        n, n_check = t.train_trajectories, t.check_trajectories or t.train_trajectories
        per_generation = 2 * learn.es_population * n + n_check
        budget = learn.es_factor * runs["policy"]["trajectories"]
        generations = max(1, math.ceil((budget - n_check) / per_generation))
        runs["es"] = evolve_policy(spec, generations=generations, progress=progress)
        try:
            tuned = tune(spec, progress=progress)
            gains["gradient"] = tuned["tuned"]
        except TuneError as err:  # a baseline that cannot run is a result, not the command's failure
            failed["gradient"] = {"error": str(err)}
            print(f"gradient-tuned gains: {err}", file=sys.stderr)
    held = evaluate_policy(spec, {k: r["policy"] for k, r in runs.items()}, gains)
    log = io.StringIO()
    writer = csv.DictWriter(log, fieldnames=["method", *runs["policy"]["log"][0]])
    writer.writeheader()
    writer.writerows({"method": k, **row} for k, r in runs.items() for row in r["log"])
    write_text(out / "train_log.csv", log.getvalue())
    methods = {
        k: {
            **held[k],
            "trajectories": r["trajectories"],
            "iterations": len(r["log"]),
            "check_cost": r["check_cost"],
            "default_check_cost": r["default_check_cost"],
        }
        for k, r in runs.items()
    }
    methods.update(failed)
    if "gradient" in gains:
        methods["gradient"] = {
            **held["gradient"],
            "trajectories": tuned["train_trajectories"],
            "iterations": tuned["iterations"],
            "tuned": tuned["tuned"],
        }
    methods["policy"]["parameters"] = runs["policy"]["policy"].n_parameters
    evaluation = {"objective": t.objective, "default_cost": held["default"]["cost"], "default": held["default"]}
    write_text(out / "evaluation.json", json.dumps({**evaluation, "methods": methods}, indent=2) + "\n")
    d = held["default"]
    print(f"wrote {out}/policy.eqx, train_log.csv, evaluation.json: held-out cost of the defaults {d['cost']:.4g}")
    for k, m in {"default": d, **methods}.items():
        if "error" in m:
            print(f"  {k}: did not run ({m['error']})")
            continue
        ood = f", out of distribution worst {m['ood_worst']:.4g}" if "ood_worst" in m else ""
        print(
            f"  {k}: {m['cost']:.4g} ({d['cost'] / m['cost']:.3g}x lower), tracking {m['tracking']:.4g}, "
            f"worst {m['worst']:.4g}{ood}, {m['failed']} of {m['draws']} failed"
            + (f", {m['trajectories']} trajectories" if "trajectories" in m else "")
        )
    return 0


def _controllers(args):
    from .controllers._registry import load_plugins, registered_controllers

    load_plugins(tuple(args.plugins))
    for name, entry in registered_controllers().items():
        needs = f"; model: {entry.model}" if entry.model != "any" else ""
        print(f"{name}: {entry.doc}{needs}")
        for key, p in entry.params.items():
            print(f"  {key} = {p.default!r}  parameter, {p.allowed()}: {p.doc}")
        for key, o in entry.options.items():
            print(f"  {key} = {o.default!r}  option, {o.allowed()}: {o.doc}")
    return 0


def main(argv=None) -> int:
    """The command line; ``argv`` (default: the process's arguments) as a list when
    called from Python, where ``sweep`` keeps the process's devices unless told.

    Every error a user can cause is one line on stderr and exit 2; an interrupt is
    exit 130.  At the command line an interrupt ends the process at once
    (``os._exit``): the interpreter's shutdown, with XLA's threads still compiling,
    can crash, and whatever was being written is a temporary file that the next run
    removes."""
    command_line = argv is None
    if command_line:
        sys.unraisablehook = _unraisable
    try:
        code = _main(argv, command_line)
    except KeyboardInterrupt:  # before a command started
        print("arfbl-jax: interrupted", file=sys.stderr)
        code = 130
    if code == 130 and command_line:
        _exit(code)
    return code


def _exit(code: int):
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _unraisable(info, default=sys.unraisablehook):
    """An interrupt raised in a callback whose exceptions are ignored (JAX's garbage
    collection callback) ends the process; it would otherwise be lost."""
    if issubclass(info.exc_type, KeyboardInterrupt):
        print("arfbl-jax: interrupted", file=sys.stderr)
        _exit(130)
    default(info)


def _main(argv, command_line: bool) -> int:
    parser = argparse.ArgumentParser(prog="arfbl-jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("simulate", help="simulate one run described by a TOML file")
    p.add_argument("config", help="TOML configuration")
    p.add_argument("--out", required=True, help="netCDF file to write")
    p.add_argument("--save-gp", metavar="FILE.npz", help="model.kind = 'gp': also write the fitted GP there")
    p.set_defaults(func=_simulate)
    p = sub.add_parser("animate", help="an animated GIF of a run written by simulate: the arm and its error")
    p.add_argument("run", help="netCDF file written by arfbl-jax simulate --out")
    p.add_argument("--out", required=True, help="GIF to write")
    p.add_argument("--fps", type=float, default=20.0, help="frames per second of playback (default 20)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per second of playback (default 1)")
    p.add_argument("--title", default=None, help="the figure's title (default: the robot and the controller)")
    p.set_defaults(func=_animate)
    p = sub.add_parser("reproduce", help="reproduce the paper's experiments")
    p.add_argument("--out", default="results", help="output folder (default: results/)")
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="2: the Panda's experiments in a second process (default where there are two cores); 1: one process",
    )
    p.set_defaults(func=_reproduce)
    p = sub.add_parser("sweep", help="run or resume a sweep described by a TOML spec")
    p.add_argument("spec", help="sweep spec (TOML)")
    p.add_argument("--out", required=True, help="store folder (created, or resumed)")
    p.add_argument("--trajectories", type=int, default=None, help="override the spec's count")
    p.add_argument(
        "--shard",
        type=_shard,
        default=None,
        metavar="K/N",
        help="run shard K of N (0 <= K < N; e.g. a SLURM array task) into a shared store",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="run the sweep as this many shards in processes pinned to a core each",
    )
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        help="run on this many CPU devices, the batch split over them (e.g. one per core; "
        "sweeps whose programs call LAPACK, RFBL on arms of more than 2 joints and GP models, are refused). "
        "With none of --devices, --jobs, --fused-loops and --shard: one device per core with fused loops, "
        "or one process per core where the program calls LAPACK",
    )
    p.add_argument(
        "--fused-loops",
        action="store_true",
        help="compile each simulation loop as one function on one thread (faster per core, slower to compile; "
        "for one device per core: --devices or --jobs)",
    )
    p.set_defaults(func=_sweep)
    p = sub.add_parser("report", help="summary tables and plots of a sweep store")
    p.add_argument("store", help="sweep store folder")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_report)
    p = sub.add_parser("tune", help="tune gains by gradient or black-box tuners, evaluate on held-out draws")
    p.add_argument("spec", help="tuning spec (TOML)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_tune)
    p = sub.add_parser(
        "train", help="train a learned residual on top of a tuning spec's controller, evaluate it on held-out draws"
    )
    p.add_argument("spec", help="tuning spec (TOML): its draws, cost and controller")
    p.add_argument("--out", required=True, help="output folder: policy.eqx, train_log.csv, evaluation.json")
    p.add_argument("--steps", type=int, help="adam steps at most (default: learn.steps)")
    p.add_argument("--learning-rate", type=float, help="adam's step (default: learn.learning_rate)")
    p.add_argument("--check-every", type=int, help="steps between checks on the check draws (learn.check_every)")
    p.add_argument("--patience", type=int, help="checks without a lower cost before stopping (learn.patience)")
    p.add_argument(
        "--baselines",
        action="store_true",
        help="also an evolution strategy on the same weights (learn.es_factor x the trajectories) and "
        "gradient-tuned gains",
    )
    p.add_argument(
        "--es-population", type=int, help="the evolution strategy's pairs a generation (learn.es_population)"
    )
    p.set_defaults(func=_train)
    p = sub.add_parser("controllers", help="list the registered controllers and their parameters")
    p.add_argument("--plugins", nargs="*", default=[], metavar="MODULE", help="modules that register more")
    p.set_defaults(func=_controllers)
    args = parser.parse_args(argv)
    args.command_line = command_line

    import arfbl_jax  # float64

    # Each command's programs stored for the next process (ARFBL_JAX_CACHE_DIR=off: none).
    arfbl_jax.enable_compilation_cache()
    try:
        return args.func(args)
    except (ValueError, OSError, ImportError) as err:  # ConfigError, SweepError, TuneError are ValueErrors
        print(f"arfbl-jax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"arfbl-jax {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - one line for any input the checks above missed
        if os.environ.get("ARFBL_JAX_TRACEBACK"):
            raise
        print(
            f"arfbl-jax {args.command}: error: {type(err).__name__}: {err} (ARFBL_JAX_TRACEBACK=1 shows where)",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())

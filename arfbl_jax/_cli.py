"""The ``arfbl-jax`` command line."""

import argparse
import sys


def _simulate(args):
    from . import _config
    from ._io import solution_dataset, write_netcdf
    from ._simulate import simulate

    cfg = _config.load(args.config)
    setup = _config.build(cfg)
    sol = simulate(
        setup.plant, setup.controller, setup.reference, e0=setup.e0, t1=setup.t1, integrator=setup.integrator
    )
    write_netcdf(solution_dataset(sol, cfg), args.out)
    m = sol.metrics
    print(
        f"wrote {args.out}: ss_rms = {float(m.ss_rms):.4g} rad, max ||e|| = {float(m.max_e):.4g} rad, "
        f"final rho = {float(m.final_rho):.4g}, status = {int(sol.status)}"
    )
    return 0 if int(sol.status) == 0 else 3


def _reproduce(args):
    from ._reproduce import reproduce

    reproduce(args.out)
    return 0


def _sweep(args):
    from ._sweep import load_spec, run_sweep

    counts = run_sweep(load_spec(args.spec), args.out, trajectories=args.trajectories)
    print(
        f"{args.out}: {counts['trajectories']} trajectories ({counts['already_done']} were done, "
        f"{counts['simulated']} simulated now)"
    )
    return 0


def _report(args):
    from ._report import report

    rows = report(args.store, args.out)
    print(f"wrote {args.out}/summary.md, summary.csv and plots ({len(rows)} rows)")
    return 0


def _tune(args):
    from ._tune import load_tune_spec, run_tune

    ev = run_tune(load_tune_spec(args.spec), args.out)
    print(
        f"wrote {args.out}/: held-out cost default {ev['default_cost']:.6g}, grid best {ev['grid_best_cost']:.6g} "
        f"({ev['grid_trajectories']} trajectories), tuned {ev['tuned_cost']:.6g} ({ev['tune_trajectories']} trajectories); "
        f"tuned / grid best {ev['tuned_vs_grid_best']:.4f} +- {ev['tuned_vs_grid_best_se']:.4f}"
    )
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="arfbl-jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("simulate", help="simulate one run described by a TOML file")
    p.add_argument("config", help="TOML configuration")
    p.add_argument("--out", required=True, help="netCDF file to write")
    p.set_defaults(func=_simulate)
    p = sub.add_parser("reproduce", help="reproduce the paper's experiments")
    p.add_argument("--out", default="results", help="output folder (default: results/)")
    p.set_defaults(func=_reproduce)
    p = sub.add_parser("sweep", help="run or resume a sweep described by a TOML spec")
    p.add_argument("spec", help="sweep spec (TOML)")
    p.add_argument("--out", required=True, help="store folder (created, or resumed)")
    p.add_argument("--trajectories", type=int, default=None, help="override the spec's count")
    p.set_defaults(func=_sweep)
    p = sub.add_parser("report", help="summary tables and plots of a sweep store")
    p.add_argument("store", help="sweep store folder")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_report)
    p = sub.add_parser("tune", help="tune k_rho and eps by gradient, evaluate on held-out draws")
    p.add_argument("spec", help="tuning spec (TOML)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=_tune)
    args = parser.parse_args(argv)

    import arfbl_jax  # noqa: F401  (float64)

    from ._config import ConfigError

    try:
        return args.func(args)
    except (ConfigError, ValueError, OSError) as err:
        print(f"arfbl-jax {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"arfbl-jax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""The ``arfbl-jax`` command line."""

import argparse
import sys


def _simulate(args):
    from . import _config
    from ._io import solution_dataset, write_netcdf
    from ._simulate import simulate

    cfg = _config.load(args.config)
    setup = _config.build(cfg)
    sol = simulate(setup.plant, setup.controller, setup.reference, e0=setup.e0, t1=setup.t1,
                   integrator=setup.integrator)
    write_netcdf(solution_dataset(sol, cfg), args.out)
    m = sol.metrics
    print(f"wrote {args.out}: ss_rms = {float(m.ss_rms):.4g} rad, max ||e|| = {float(m.max_e):.4g} rad, "
          f"final rho = {float(m.final_rho):.4g}, status = {int(sol.status)}")
    return 0 if int(sol.status) == 0 else 3


def _reproduce(args):
    from ._reproduce import reproduce

    reproduce(args.out)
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

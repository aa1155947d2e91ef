"""Throughput of the ARFBL experiment-1 closed loop (T = 1 s, dt = 1 ms, float64,
classical RK4, the paper's hard switching law evaluated pointwise), against baselines
of the same equations run in the same process:

- ``jax_scan``: a bare ``jax.lax.scan`` RK4 over a hand-fused structure-of-arrays
  vector field (no metrics, no outputs), and ``jax_scan_sincos`` the same with the
  package's vectorised ``sincos`` for XLA's sines and cosines (these equations alone),
  ``jax_scan_sincos_f32`` that scan in float32 (``f32_vs_f64_scan``: what float32 gains
  on these equations alone);
- ``numpy_batched``: the same structure-of-arrays RK4 in NumPy over the batch;
- ``scipy_loop``: SciPy ``solve_ivp`` (RK45, rtol 1e-6, atol 1e-9) per trajectory, over
  the first 0.01 s (the hard law's chattering takes it over 10^5 steps per second).

``arfbl_jax_switched`` is the package's default treatment of the hard law (rho planned
over each step from the closed loop linearised at every stage), timed beside them,
``arfbl_jax_sliding`` the equivalent treatment (rho follows its sliding faces, one
linearisation per evaluation), and
``arfbl_jax_zoh`` the real-robot mode: the controller sampled at 1 kHz, its torque held
over 4 plant steps of 0.25 ms (``arfbl_jax.Loop``), ``arfbl_jax_f32`` the same loop as
``arfbl_jax`` with ``Integrator(precision="float32")``, ``arfbl_jax_1core`` the same
program in a process pinned to one core (``taskset``), ``arfbl_jax_2proc`` one such
process per core at once (two on a 2-core machine; what ``arfbl-jax sweep --jobs N``
does), and
``arfbl_jax_sharded`` one process with one CPU device per core
(``JAX_NUM_CPU_DEVICES``), the batch sharded over them;
``arfbl_jax_sharded_fused`` the same with every loop compiled as one function
(``arfbl-jax sweep --fused-loops``).  The one-core and sharded processes time the
float32 program too, interleaved with the float64 one (``f32_vs_f64_1core``,
``f32_vs_f64_sharded``, ``f32_vs_f64_sharded_fused``).

Figures are simulated seconds per wall-clock second; compile time is excluded and
reported separately.  The last line printed is one JSON object.

    python sweeps/benchmark.py            # B = 4096 (about 5 minutes on 2 cores)
    python sweeps/benchmark.py --quick    # B = 64, no separate processes, no ablations (a smoke run)
"""

import argparse
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import solve_ivp

import arfbl_jax as aj
from arfbl_jax._cli import FUSED_LOOPS
from arfbl_jax.core._misc import sincos

T1, DT = 1.0, 1e-3
T_SCIPY = 0.01
K_RHO, EPS, KP, KD = 1000.0, 0.5, 100.0, 20.0


def _params(arm):
    return {k: float(getattr(arm, k)) for k in ("m1", "m2", "l1", "lc1", "lc2", "I1", "I2", "gravity")}


def soa_field(xp, t, y, plant, model, omega, A, Q, ref_trig=None, arm_trig=None):
    """ARFBL closed loop (hard law) on a structure of arrays: every entry of ``y`` is a
    batch vector; ``omega`` has shape (2, K, batch).  ``ref_trig`` / ``arm_trig``
    replace the reference's / the arm's ``x -> (sin x, cos x)`` (for timing only)."""
    q1, q2, v1, v2, rho = y
    sincos = lambda x: (xp.sin(x), xp.cos(x))
    ref_trig, arm_trig = ref_trig or sincos, arm_trig or sincos
    s, c = ref_trig(omega * t)
    qd, vd, ad = A * s.sum(1), A * (omega * c).sum(1), -A * (omega**2 * s).sum(1)
    e1, e2, ed1, ed2 = qd[0] - q1, qd[1] - q2, vd[0] - v1, vd[1] - v2
    xi = (e1, e2, ed1, ed2)
    z1 = sum(Q[2, j] * xi[j] for j in range(4))
    z2 = sum(Q[3, j] * xi[j] for j in range(4))
    zn = xp.sqrt(z1 * z1 + z2 * z2)
    den = xp.maximum(zn, EPS)
    u1 = ad[0] + KP * e1 + KD * ed1 + rho * z1 / den
    u2 = ad[1] + KP * e2 + KD * ed2 + rho * z2 / den
    (s2, c2), c1, c12 = arm_trig(q2), arm_trig(q1)[1], arm_trig(q1 + q2)[1]

    def terms(p):
        a = p["m2"] * p["l1"] * p["lc2"]
        m22 = p["I2"] + p["m2"] * p["lc2"] ** 2
        m12 = m22 + a * c2
        m11 = p["I1"] + p["m1"] * p["lc1"] ** 2 + m22 + p["m2"] * p["l1"] ** 2 + 2 * a * c2
        h = -a * s2
        g2 = p["m2"] * p["lc2"] * p["gravity"] * c12
        g1 = (p["m1"] * p["lc1"] + p["m2"] * p["l1"]) * p["gravity"] * c1 + g2
        return m11, m12, m22, h * (2 * v1 + v2) * v2 + g1, -h * v1 * v1 + g2

    a11, a12, a22, an1, an2 = terms(model)
    tau1, tau2 = a11 * u1 + a12 * u2 + an1, a12 * u1 + a22 * u2 + an2
    m11, m12, m22, n1, n2 = terms(plant)
    b1, b2 = tau1 - n1, tau2 - n2
    det = m11 * m22 - m12 * m12
    qa1, qa2 = (m22 * b1 - m12 * b2) / det, (m11 * b2 - m12 * b1) / det
    xid = (ed1, ed2, ad[0] - qa1, ad[1] - qa2)
    vdot = 2 * sum(xi[i] * Q[i, j] * xid[j] for i in range(4) for j in range(4))
    drho = K_RHO * xp.where((vdot >= 0) & (zn >= EPS), 1.0, 0.0)
    return (v1, v2, qa1, qa2, drho)


def rk4_step(f, t, y, dt):
    add = lambda y, k, h: tuple(a + h * b for a, b in zip(y, k))
    k1 = f(t, y)
    k2 = f(t + dt / 2, add(y, k1, dt / 2))
    k3 = f(t + dt / 2, add(y, k2, dt / 2))
    k4 = f(t + dt, add(y, k3, dt))
    return tuple(a + dt / 6 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(y, k1, k2, k3, k4))


def _initial(omega, A=0.25):
    """(q, qdot, rho) at t = 0 from omega of shape (2, K, B), with e0 = 0."""
    B = omega.shape[-1]
    v = A * omega.sum(1)
    return (np.zeros(B), np.zeros(B), v[0], v[1], np.zeros(B))


def _wall(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def _timed(fn, *args, repeat=1):
    """(result, compile time, best run time): the first call compiles and runs."""
    out, first = _wall(fn, *args)
    best = min(_wall(fn, *args)[1] for _ in range(repeat))
    return out, first - best, best


def _best_interleaved(calls, repeat):
    """Best wall time of each ``(fn, args)`` of ``calls``, run in turn ``repeat`` times
    (interleaved: each sees the same drifts of this machine's speed)."""
    best = [math.inf] * len(calls)
    for _ in range(repeat):
        for i, (fn, args) in enumerate(calls):
            best[i] = min(best[i], _wall(fn, *args)[1])
    return best


def sweep_worker(store, trajectories, t1, chunk):
    """Time the sweep engine (the first chunk compiles, the rest is timed) and, in the
    same process, raw ``simulate`` on one batch of the same size, controller and T."""
    import os
    import shutil

    spec = aj.SweepSpec.from_dict(
        {
            "sweep": {"trajectories": trajectories, "chunk_size": chunk, "batch": chunk, "controllers": ["arfbl"]},
            "base": {"run": {"t1": t1}, "switching": {"sliding": "pointwise"}},
        }
    )
    plant, gains = aj.RRArm(), aj.Gains.default()
    ctrl = aj.ARFBL(aj.nominal_model(plant), gains, k_rho=K_RHO, eps=EPS, sliding="pointwise")
    refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(1), chunk))
    sim = jax.jit(jax.vmap(lambda r: aj.simulate(plant, ctrl, r, t1=t1).metrics))
    _, _, t_raw = _timed(sim, refs)
    shutil.rmtree(store, ignore_errors=True)
    aj.run_sweep(spec, store, trajectories=chunk, progress=False)
    t0, cpu0 = time.perf_counter(), os.times()
    aj.run_sweep(spec, store, progress=False)
    wall, cpu1 = time.perf_counter() - t0, os.times()
    rate = (trajectories - chunk) * t1 / wall
    shutil.rmtree(store, ignore_errors=True)
    out = {
        "sim_s_per_s": rate,
        "simulate_sim_s_per_s": chunk * t1 / t_raw,
        "cores_busy": (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / wall,
        "peak_rss_mb": _peak_rss_mb(),
    }
    print(json.dumps(out))


def _cli_sweep_rate(B, flags):
    """sim-s/s of ``arfbl-jax sweep`` (RR ARFBL, pointwise law, T = 1 s, chunks of B)
    with ``flags``, each run its own process with the compilation cache warm: the rate
    of the trajectories a long run adds to a short one, so that start-up, tracing and
    the cache's loading cancel.  ``None`` if a run fails."""
    import subprocess
    import sys
    import tempfile

    text = (
        f'[sweep]\ntrajectories = {4 * B}\nchunk_size = {B}\nbatch = {B}\ncontrollers = ["arfbl"]\n'
        f'[base.run]\nt1 = {T1}\n[base.switching]\nsliding = "pointwise"\n'
    )
    with tempfile.TemporaryDirectory() as tmp:
        spec = f"{tmp}/spec.toml"
        with open(spec, "w") as f:
            f.write(text)

        def wall(n, store):
            cmd = [sys.executable, "-m", "arfbl_jax._cli", "sweep", spec, "--out", f"{tmp}/{store}"]
            t0 = time.perf_counter()
            done = subprocess.run([*cmd, "--trajectories", str(n), *flags], capture_output=True, text=True)
            if done.returncode != 0:
                print(done.stderr[-2000:])
                return None
            return time.perf_counter() - t0

        walls = [wall(B, "warm"), wall(B, "short"), wall(4 * B, "long")]
        return None if None in walls else 3 * B * T1 / (walls[2] - walls[1])


def _peak_rss_mb():
    # VmHWM, not getrusage's ru_maxrss: on Linux ru_maxrss survives exec, so a worker
    # started by a big parent would report the parent's peak.
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024


def grad_worker(mode, B=16, repeat=5):
    """Time (and peak memory) of one gradient of the tuning batch cost w.r.t.
    (k_rho, eps), relative to one forward evaluation of the same batch."""
    from arfbl_jax.experiments._tune import BatchCost

    spec = aj.TuneSpec.from_dict(
        {
            "tune": {"train_trajectories": B, "tv_weight": 1e-7},
            "grid": {"k_rho": [1000.0], "eps": [0.5]},
            "base": {"run": {"t1": T1}},
        }
    )
    cost = BatchCost.make(spec, 0, B, "smooth")

    def loss(x, per_draw=False):
        c = cost({"k_rho": jnp.exp(x[0]), "eps": jnp.exp(x[1])})[0]
        return c if per_draw else jnp.mean(c)

    x = jnp.log(jnp.array([1000.0, 0.5]))
    # Value and gradient together, as tune() computes them (forward: one shared primal,
    # each draw's cost and gradient).
    fns = {
        "value": jax.jit(loss),
        "forward": jax.jit(jax.jacfwd(lambda x: (lambda c: (c, c))(loss(x, True)), has_aux=True)),
        "reverse": jax.jit(jax.value_and_grad(loss)),
    }
    # Interleaved repeats, best of each: on two cores this small batch's times swing by
    # tens of % from run to run, and one method timed after the other gives unstable ratios.
    _wall(fns["value"], x)  # compiles
    _wall(fns[mode], x)
    t_val, t = _best_interleaved([(fns["value"], (x,)), (fns[mode], (x,))], repeat)
    rss = _peak_rss_mb()
    print(json.dumps({"mode": mode, "ratio": t / t_val, "seconds": t, "value_seconds": t_val, "peak_rss_mb": rss}))


def sim_worker(B, sharded=False, f32=False, repeat=2):
    """Throughput of the ``arfbl_jax`` row's program at batch ``B`` (best of ``repeat``),
    with ``sharded`` the batch sharded over the local devices; with ``f32`` also that of
    the same program in float32, the two interleaved."""
    plant = aj.RRArm()
    ctrl = aj.ARFBL(aj.nominal_model(plant), aj.Gains.default(), k_rho=K_RHO, eps=EPS, sliding="pointwise")
    refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(1), B))
    precisions = ("float64", "float32") if f32 else ("float64",)
    sims = [
        jax.jit(
            jax.vmap(lambda r, p=p: aj.simulate(plant, ctrl, r, t1=T1, integrator=aj.Integrator(precision=p)).metrics)
        )
        for p in precisions
    ]
    if sharded:
        mesh = jax.sharding.Mesh(np.array(jax.local_devices()), ("batch",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        refs = jax.device_put(refs, sharding)
        sims = [jax.jit(sim, in_shardings=sharding, out_shardings=sharding) for sim in sims]
    for sim in sims:
        _wall(sim, refs)  # compiles
    t = _best_interleaved([(sim, (refs,)) for sim in sims], repeat)
    print(json.dumps({f"{p}_sim_s_per_s": B * T1 / ti for p, ti in zip(precisions, t)}))


def _pinned(B, cores, f32=False):
    """The total throughputs of ``sim_worker`` processes run at once, one pinned to each
    of ``cores`` (``{"float64_sim_s_per_s": ...}``, with ``f32`` float32's too); None
    without taskset."""
    import shutil
    import subprocess
    import sys

    if shutil.which("taskset") is None:
        print("taskset not found: no pinned rows")
        return None
    flags = ["--f32"] if f32 else []
    cmd = lambda c: ["taskset", "-c", str(c), sys.executable, __file__, "--sim-worker", str(B), *flags]
    procs = [subprocess.Popen(cmd(c), stdout=subprocess.PIPE, text=True) for c in cores]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    return {k: sum(o[k] for o in outs) for k in outs[0]}


def _sharded(B, fused=False):
    """``sim_worker``'s throughputs (float64, float32) with one CPU device per core of
    this process, the batch sharded over them (each device runs its shard independently
    of the other), with ``fused`` every loop compiled as one function (``arfbl-jax sweep
    --fused-loops``); None if it gave no result in time (forced host devices have hung
    in XLA's CPU client)."""
    flags = [os.environ.get("XLA_FLAGS"), FUSED_LOOPS if fused else None]
    env = {
        **os.environ,
        "JAX_NUM_CPU_DEVICES": str(len(os.sched_getaffinity(0))),
        "XLA_FLAGS": " ".join(filter(None, flags)),
    }
    return _worker(["--sim-worker", str(B), "--sharded", "--f32"], env=env)


def _sweep(args):
    """A sweep worker's result (into a temporary store), or None."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        return _worker(["--sweep-worker", f"{tmp}/store", *map(str, args)])


def _worker(flags, env=None, timeout=300):
    """The last line (JSON) of this script run with ``flags``, or None if it gave none
    in ``timeout`` s."""
    import subprocess
    import sys

    cmd = [sys.executable, __file__, *flags]
    try:
        out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True, timeout=timeout).stdout
    except subprocess.TimeoutExpired:
        print(f"{' '.join(flags)}: no result in {timeout} s, killed")
        return None
    return json.loads(out.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="small batches (smoke run)")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs per method (best kept)")
    parser.add_argument("--sweep-worker", nargs=4, metavar=("STORE", "N", "T1", "CHUNK"), help=argparse.SUPPRESS)
    parser.add_argument("--grad-worker", help=argparse.SUPPRESS)
    parser.add_argument("--sim-worker", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--sharded", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--f32", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.sim_worker:
        return sim_worker(args.sim_worker, args.sharded, args.f32)
    if args.grad_worker:
        return grad_worker(args.grad_worker)
    if args.sweep_worker:
        store, n, t1, chunk = args.sweep_worker
        return sweep_worker(store, int(n), float(t1), int(chunk))
    start = time.perf_counter()
    batches = [64] if args.quick else [4096]
    plant, model = aj.RRArm(), aj.nominal_model(aj.RRArm())
    gains = aj.Gains.default()
    ctrl = aj.ARFBL(model, gains, k_rho=K_RHO, eps=EPS, sliding="pointwise")
    sliding = aj.ARFBL(model, gains, k_rho=K_RHO, eps=EPS, sliding="equivalent")
    switched = aj.ARFBL(model, gains, k_rho=K_RHO, eps=EPS)
    Q = np.asarray(gains.Q())
    P, Ph = _params(plant), _params(model)
    n_steps = round(T1 / DT)
    print(f"device: {jax.devices()[0].device_kind}, {jax.device_count()} device(s); T = {T1} s, dt = {DT} s, float64")
    print(f"{'B':>6} {'method':>14} {'compile [s]':>12} {'run [s]':>9} {'sim-s/s':>10}")
    results, compiles, f32_gap = {}, {}, {}

    sim = jax.jit(jax.vmap(lambda r: aj.simulate(plant, ctrl, r, t1=T1)))
    sim_sliding = jax.jit(jax.vmap(lambda r: aj.simulate(plant, sliding, r, t1=T1).metrics))
    sim_switched = jax.jit(jax.vmap(lambda r: aj.simulate(plant, switched, r, t1=T1).metrics))
    zoh = dict(integrator=aj.Integrator(dt=DT / 4), loop=aj.Loop(control_dt=DT))
    sim_zoh = jax.jit(jax.vmap(lambda r: aj.simulate(plant, ctrl, r, t1=T1, **zoh).metrics))
    f32 = aj.Integrator(precision="float32")
    sim_f32 = jax.jit(jax.vmap(lambda r: aj.simulate(plant, ctrl, r, t1=T1, integrator=f32)))

    def make_scan(f32=False, **trig):
        def scan(omega, y0):
            f = lambda t, y: soa_field(jnp, t, y, P, Ph, omega, 0.25, Q, **trig)

            def step(carry, _):
                k, y = carry
                return (k + 1, rk4_step(f, k * DT, y, DT)), None

            return jax.lax.scan(step, (0, y0), length=n_steps)[0][1]

        def scan_f32(omega, y0):
            with jax.enable_x64(False):  # every constant traced in float32 too
                return scan(omega, y0)

        return jax.jit(scan_f32 if f32 else scan)

    # Where the bare scan's time goes: the same program with the sines and cosines
    # replaced by a bounded sawtooth (three cheap operations; wrong values, same data flow).
    def sawtooth(x):
        f = x - jnp.round(x)
        return f, 1 - 2 * jnp.abs(f)

    scan = make_scan()
    scan_no_ref_trig = make_scan(ref_trig=sawtooth)
    scan_no_trig = make_scan(ref_trig=sawtooth, arm_trig=sawtooth)
    # The bare scan with the package's vectorised sincos in place of XLA's.
    scan_sincos = make_scan(ref_trig=sincos, arm_trig=sincos)
    # What float32 gains on these equations alone: the yardstick of arfbl_jax_f32's ratio.
    scan_sincos_f32 = make_scan(f32=True, ref_trig=sincos, arm_trig=sincos)
    for B in batches:
        refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(1), B))
        omega = np.moveaxis(np.asarray(refs.omega), 0, -1)
        y0 = _initial(omega)
        row = {}
        # Interleaved repeats, best of each: this machine's timings vary by ~15%.
        scan_args = (jnp.asarray(omega), tuple(map(jnp.asarray, y0)))
        sol, c_sim, t_sim = _timed(sim, refs)
        y_scan, c_scan, t_scan = _timed(scan, *scan_args)
        _, c_sl, t_sl = _timed(sim_sliding, refs)
        _, c_sw, t_sw = _timed(sim_switched, refs)
        _, c_zoh, t_zoh = _timed(sim_zoh, refs)
        sol32, c_32, t_32 = _timed(sim_f32, refs)
        calls = [(sim, (refs,)), (scan, scan_args), (sim_sliding, (refs,)), (sim_switched, (refs,))]
        calls += [(sim_zoh, (refs,)), (sim_f32, (refs,))]
        more = _best_interleaved(calls, args.repeat - 1)
        firsts = (t_sim, t_scan, t_sl, t_sw, t_zoh, t_32)
        t_sim, t_scan, t_sl, t_sw, t_zoh, t_32 = (min(a, b) for a, b in zip(firsts, more))
        row["arfbl_jax"] = (c_sim, t_sim)
        row["jax_scan"] = (c_scan, t_scan)
        row["arfbl_jax_sliding"] = (c_sl, t_sl)
        row["arfbl_jax_switched"] = (c_sw, t_sw)
        row["arfbl_jax_zoh"] = (c_zoh, t_zoh)
        row["arfbl_jax_f32"] = (c_32, t_32)
        gap = float(np.max(np.abs(np.asarray(sol.obs.q[:, -1, 0]) - np.asarray(y_scan[0]))))
        assert gap < 1e-9, f"package and bare scan disagree by {gap}"
        f32_gap[B] = float(np.max(np.abs(np.asarray(sol.obs.q) - np.asarray(sol32.obs.q))))
        print(f"{B:>6} float32 against float64: max |q| difference {f32_gap[B]:.1e} rad")
        if B <= 256 or not args.quick:
            y = y0
            t0 = time.perf_counter()
            f = lambda t, y: soa_field(np, t, y, P, Ph, omega, 0.25, Q)
            steps = n_steps if B >= 256 else n_steps // 10  # B = 1: time a tenth of T
            for k in range(steps):
                y = rk4_step(f, k * DT, y, DT)
            row["numpy_batched"] = (0.0, (time.perf_counter() - t0) * n_steps / steps)
        if not args.quick:  # a smoke run skips the four ablation programs
            ablations = [(f, scan_args) for f in (scan, scan_no_ref_trig, scan_no_trig, scan_sincos)]
            ablations.append((scan_sincos_f32, jax.tree.map(lambda x: x.astype(jnp.float32), scan_args)))
            for f, a in ablations[1:]:
                _wall(f, *a)  # compiles
            t_full, t_ref, t_none, t_sincos, t_sincos_32 = _best_interleaved(ablations, 1)
            print(
                f"{B:>6} bare scan with the package's sincos: {B * T1 / t_sincos:.1f} sim-s/s "
                f"(arfbl_jax runs at {t_sincos / row['arfbl_jax'][1]:.2f}x it); in float32 "
                f"{B * T1 / t_sincos_32:.1f} ({t_sincos / t_sincos_32:.2f}x float64)"
            )
            print(
                f"{B:>6} bare scan without the reference's sin/cos: {t_ref / t_full:.0%} of its time; "
                f"without any sin/cos: {t_none / t_full:.0%}"
            )
            trig_share = {"reference": 1 - t_ref / t_full, "all": 1 - t_none / t_full}
            rate_sincos = B * T1 / t_sincos
            rate_sincos_32 = B * T1 / t_sincos_32
        for name, (c, t) in row.items():
            results[(B, name)] = B * T1 / t
            compiles[(B, name)] = c
            print(f"{B:>6} {name:>14} {c:>12.2f} {t:>9.2f} {B * T1 / t:>10.1f}")

    # SciPy: one trajectory, adaptive RK45 on the same field, over the first T_SCIPY s.
    n_scipy = 1
    refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(1), n_scipy))
    omega_all = np.moveaxis(np.asarray(refs.omega), 0, -1)
    t0 = time.perf_counter()
    for i in range(n_scipy):
        om = omega_all[..., i : i + 1]
        rhs = lambda t, y, om=om: np.concatenate(soa_field(np, t, tuple(y[:, None]), P, Ph, om, 0.25, Q))
        sol = solve_ivp(rhs, (0, T_SCIPY), np.concatenate(_initial(om)), method="RK45", rtol=1e-6, atol=1e-9)
    t_scipy = (time.perf_counter() - t0) / n_scipy
    results[(1, "scipy_loop")] = T_SCIPY / t_scipy
    print(
        f"{1:>6} {'scipy_loop':>14} {0.0:>12.2f} {t_scipy:>9.2f} {T_SCIPY / t_scipy:>10.1f}   "
        f"(T = {T_SCIPY} s, {sol.t.size} RK45 steps)"
    )

    # The GP model (experiment 2) in the same closed loop, and the cost of one
    # right-hand-side evaluation against the analytic model's.
    data = aj.identification_data(jax.random.key(0), plant)
    gp = aj.GPModel.from_fit(data, jax.jit(lambda d, k: aj.fit_gp(d, key=k))(data, jax.random.key(0)))
    ctrl_gp = aj.ARFBL(gp, gains, k_rho=500.0, eps=EPS, sliding="pointwise")
    B_gp = 64 if args.quick else 256
    refs = jax.vmap(aj.SinusoidReference.random)(jax.random.split(jax.random.key(1), B_gp))
    sim_gp = jax.jit(jax.vmap(lambda r: aj.simulate(plant, ctrl_gp, r, t1=T1)))
    _, c_gp, t_gp = _timed(sim_gp, refs)
    results[(B_gp, "arfbl_jax_gp")] = B_gp * T1 / t_gp
    print(f"{B_gp:>6} {'arfbl_jax_gp':>14} {c_gp:>12.2f} {t_gp:>9.2f} {B_gp * T1 / t_gp:>10.1f}")
    rhs_ns = {}
    states = (jnp.zeros((4096, 2)) + 0.1, jnp.ones((4096, 2)), jnp.full(4096, 5.0))
    ref0 = aj.SinusoidReference.random(jax.random.key(0))
    for name, c in (("analytic", ctrl), ("gp", ctrl_gp)):
        f = jax.jit(jax.vmap(lambda y, c=c: aj.closed_loop(0.3, y, plant, c, ref0)[0]))
        _, _, t = _timed(f, states, repeat=20)
        rhs_ns[name] = t / 4096 * 1e9
    # The GP loop's floor: its exponentials alone (two kernel factors, q and qdot, per
    # joint and training point), as one elementwise exp over the same number of values.
    n_exp = 2 * gp.X.shape[0] * gp.n_joints
    x = -jnp.abs(jax.random.normal(jax.random.key(0), (4096, n_exp)))
    _, _, t = _timed(jax.jit(jnp.exp), x, repeat=20)
    rhs_ns["gp_exp_floor"] = t / 4096 * 1e9
    print(
        f"right-hand side, per state (batch 4096): analytic {rhs_ns['analytic']:.0f} ns, "
        f"GP {rhs_ns['gp']:.0f} ns ({rhs_ns['gp'] / rhs_ns['analytic']:.1f}x); the GP's {n_exp} exponentials "
        f"({gp.X.shape[0]} points) alone {rhs_ns['gp_exp_floor']:.0f} ns: the GP's right-hand side is "
        f"{rhs_ns['gp'] / rhs_ns['gp_exp_floor']:.1f}x that floor"
    )
    B = batches[-1]
    # Separate processes (compiling their own programs) take most of a minute each.
    more = {} if args.quick else _processes(B, results[(B, "arfbl_jax")])

    summary = {
        "B": B,
        "arfbl_jax": results[(B, "arfbl_jax")],
        "jax_scan": results[(B, "jax_scan")],
        "numpy_batched": results.get((B, "numpy_batched")),
        "scipy_loop": results[(1, "scipy_loop")],
    }
    summary["arfbl_jax_sliding"] = results[(B, "arfbl_jax_sliding")]
    # The first call's whole cost (tracing, lowering and XLA's compile) less one run.
    summary["compile_s_arfbl_jax"] = compiles[(B, "arfbl_jax")]
    summary["compile_s_arfbl_jax_sliding"] = compiles[(B, "arfbl_jax_sliding")]
    summary["arfbl_jax_switched"] = results[(B, "arfbl_jax_switched")]
    summary["compile_s_arfbl_jax_switched"] = compiles[(B, "arfbl_jax_switched")]
    summary["switched_vs_sliding"] = summary["arfbl_jax_switched"] / summary["arfbl_jax_sliding"]
    summary["arfbl_jax_zoh"] = results[(B, "arfbl_jax_zoh")]
    summary["zoh_vs_continuous"] = summary["arfbl_jax_zoh"] / summary["arfbl_jax"]
    summary["arfbl_jax_f32"] = results[(B, "arfbl_jax_f32")]
    summary["f32_vs_f64"] = summary["arfbl_jax_f32"] / summary["arfbl_jax"]
    summary["f32_max_dq"] = f32_gap[B]
    if not args.quick:
        summary["trig_share_reference"] = trig_share["reference"]
        summary["trig_share_all"] = trig_share["all"]
        summary["jax_scan_sincos"] = rate_sincos
        summary["jax_scan_sincos_f32"] = rate_sincos_32
        summary["f32_vs_f64_scan"] = rate_sincos_32 / rate_sincos
    summary["slowdown_vs_scan"] = summary["jax_scan"] / summary["arfbl_jax"]
    summary["speedup_vs_numpy"] = summary["arfbl_jax"] / summary["numpy_batched"]
    summary["speedup_vs_scipy"] = summary["arfbl_jax"] / summary["scipy_loop"]
    for b in batches:
        summary[f"arfbl_jax_B{b}"] = results[(b, "arfbl_jax")]
    summary["B_gp"] = B_gp
    summary["arfbl_jax_gp"] = results[(B_gp, "arfbl_jax_gp")]
    summary["rhs_ns_analytic"] = rhs_ns["analytic"]
    summary["rhs_ns_gp"] = rhs_ns["gp"]
    summary["rhs_ns_gp_exp_floor"] = rhs_ns["gp_exp_floor"]
    summary.update(more)  # keys missing: --quick, or a worker gave no result
    summary["benchmark_seconds"] = time.perf_counter() - start
    print(json.dumps({k: (float(f"{v:.4g}") if isinstance(v, float) else v) for k, v in summary.items()}))


def _processes(B, rate_2core):
    """The measurements that need processes of their own: one core, two pinned
    processes, a device per core, the sweep engine, a 100,000-trajectory sweep's
    memory, the gradients.  They share one compilation cache: most of them compile
    the same programs (compile time is not what they measure)."""
    import tempfile

    with tempfile.TemporaryDirectory() as cache:
        saved = dict(os.environ)
        os.environ.update(JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
        try:
            return _measure_processes(B, rate_2core)
        finally:
            os.environ.clear()
            os.environ.update(saved)


def _measure_processes(B, rate_2core):
    out = {}
    cores = sorted(os.sched_getaffinity(0))
    one, two = _pinned(B, cores[:1], f32=True), _pinned(B, cores)
    if one and two:
        one, one_32, two = one["float64_sim_s_per_s"], one["float32_sim_s_per_s"], two["float64_sim_s_per_s"]
        print(f"{B:>6} {'arfbl_jax_1core':>14} {'':>12} {'':>9} {one:>10.1f}")
        print(f"{B:>6} {'arfbl_jax_2proc':>14} {'':>12} {'':>9} {two:>10.1f}")
        print(f"two cores / one core: one process {rate_2core / one:.2f}x, two pinned processes {two / one:.2f}x")
        print(f"{B:>6} float32 on one core: {one_32:.1f} sim-s/s ({one_32 / one:.2f}x float64 on one core)")
        out.update(
            arfbl_jax_1core=one, two_cores_vs_one=rate_2core / one, arfbl_jax_2proc=two, two_procs_vs_one=two / one
        )
        out.update(arfbl_jax_f32_1core=one_32, f32_vs_f64_1core=one_32 / one)
        # One device per core, then the same with fused loops, each against the one before.
        base, base_name = one, "one core"
        for name, ratio_key in (("sharded", "sharded_vs_one_core"), ("sharded_fused", "fused_vs_sharded")):
            res = _sharded(B, fused=name == "sharded_fused")
            if not res:
                break
            f64, f32 = res["float64_sim_s_per_s"], res["float32_sim_s_per_s"]
            print(f"{B:>6} {'arfbl_jax_' + name:>14} {'':>12} {'':>9} {f64:>10.1f}  ({f64 / base:.2f}x {base_name})")
            print(f"{B:>6} float32 {name}: {f32:.1f} sim-s/s ({f32 / f64:.2f}x float64)")
            out.update({f"arfbl_jax_{name}": f64, ratio_key: f64 / base})
            out.update({f"arfbl_jax_f32_{name}": f32, f"f32_vs_f64_{name}": f32 / f64})
            base, base_name = f64, "sharded"

    # The sweep engine (chunks of B, streamed to a store) against raw simulate of one
    # batch of B with the same controller and T, timed in the same subprocess.
    w1 = _sweep((3 * B, T1, B))
    if w1:
        print(
            f"sweep engine, chunks of {B}, T = {T1} s: {w1['sim_s_per_s']:.1f} sim-s/s; raw simulate in the same "
            f"process {w1['simulate_sim_s_per_s']:.1f} (ratio {w1['sim_s_per_s'] / w1['simulate_sim_s_per_s']:.2f}); "
            f"{w1['cores_busy']:.2f} cores busy"
        )
        out.update(
            sweep_engine=w1["sim_s_per_s"], sweep_engine_vs_simulate=w1["sim_s_per_s"] / w1["simulate_sim_s_per_s"]
        )
    # `arfbl-jax sweep` as a user runs it: no flags (the machine's best setting) against
    # one device with XLA's threads, the default before it.
    rates = {name: _cli_sweep_rate(B, flags) for name, flags in (("default", []), ("one_device", ["--devices", "1"]))}
    if all(rates.values()):
        ratio = rates["default"] / rates["one_device"]
        print(
            f"arfbl-jax sweep, chunks of {B}: no flags {rates['default']:.1f} sim-s/s, --devices 1 "
            f"{rates['one_device']:.1f} ({ratio:.2f}x)"
        )
        out.update(
            sweep_default=rates["default"], sweep_one_device=rates["one_device"], sweep_default_vs_one_device=ratio
        )
    # Peak memory of a 100,000-trajectory metrics-only sweep (T = 0.2 s to keep the
    # benchmark short: metrics-only memory does not grow with T).
    big = _sweep((100_000, 0.2, 4096))
    if big:
        print(f"100000-trajectory metrics-only sweep: peak RSS {big['peak_rss_mb']:.0f} MB")
        out["sweep_peak_rss_mb_100k"] = big["peak_rss_mb"]

    # Gradient of the tuning cost (B = 16, T = 1 s): forward vs reverse mode, each in
    # its own process for its peak memory.
    for mode in ("value", "forward", "reverse"):
        g = _worker(["--grad-worker", mode])
        if g is None:
            continue
        print(
            f"tuning gradient, {mode:8s}: {g['seconds']:.2f} s ({g['ratio']:.2f}x one forward batch), "
            f"peak RSS {g['peak_rss_mb']:.0f} MB"
        )
        if mode != "value":
            out[f"grad_{mode}_ratio"] = g["ratio"]
        out[f"grad_{mode}_rss_mb"] = g["peak_rss_mb"]
    return out


if __name__ == "__main__":
    main()

"""The arm in motion: skeletons from the forward kinematics, GIFs of a run in 2-D and
3-D, the payload drawn while it is held, and ``arfbl-jax animate`` of a saved run."""

import numpy as np
import pytest
import xarray as xr
from PIL import Image

import arfbl_jax as aj
from arfbl_jax._cli import main

RUN = """
[run]
controller = "arfbl"
t1 = 0.6
[plant]
payload_mass = 1.5
payload_t_on = 0.15
payload_t_off = 0.45
payload_ramp = 0.01
[switching]
sliding = "pointwise"
[integrator]
save_dt = 0.01
"""


@pytest.fixture(scope="module")
def run_file(tmp_path_factory):
    """An RR run with a payload held from 0.15 to 0.45 s, written by the command line."""
    tmp = tmp_path_factory.mktemp("run")
    (tmp / "run.toml").write_text(RUN)
    assert main(["simulate", str(tmp / "run.toml"), "--out", str(tmp / "run.nc")]) == 0
    return tmp / "run.nc"


def _frames(path):
    with Image.open(path) as im:
        out = []
        for k in range(im.n_frames):
            im.seek(k)
            out.append(np.asarray(im.convert("RGB"), dtype=int))
    return out


def _payload_pixels(frame):  # the payload's colour, #D55E00
    r, g, b = frame[..., 0], frame[..., 1], frame[..., 2]
    return int(np.sum((abs(r - 0xD5) < 30) & (abs(g - 0x5E) < 30) & (b < 40)))


def test_skeletons_are_the_forward_kinematics():
    q = np.array([0.3, -0.7])
    rr = aj.RRArm()
    np.testing.assert_allclose(
        rr.skeleton(q),
        [
            [0, 0, 0],
            [0.3 * np.cos(0.3), 0.3 * np.sin(0.3), 0],
            [0.3 * np.cos(0.3) + 0.15 * np.cos(-0.4), 0.3 * np.sin(0.3) + 0.15 * np.sin(-0.4), 0],
        ],
        atol=1e-15,
    )
    panda = aj.robots.panda()
    q7 = np.asarray(aj.robots.HOME["panda"]) + 0.2
    points = panda.skeleton(q7)
    assert points.shape == (panda.n_joints + 2, 3)
    np.testing.assert_allclose(points[1:-1], panda.link_poses(q7)[1], atol=1e-15)
    np.testing.assert_allclose(points[-1], panda.tip_pose(q7)[1], atol=1e-15)
    held = aj.TimedPayload(panda, mass=2.0, t_on=1.0, t_off=2.0, ramp=0.1)
    np.testing.assert_array_equal(held.skeleton(q7), points)
    assert (
        float(held.held_mass(0.5)) == 0.0 and float(held.held_mass(1.5)) == 2.0 and float(panda.held_mass(1.5)) == 0.0
    )
    with pytest.raises(NotImplementedError, match="GPModel has no kinematics"):
        aj.AbstractModel.skeleton(object.__new__(aj.GPModel), q)


def test_a_saved_run_comes_back_and_animates_with_its_payload(tmp_path, run_file, capsys):
    """The run file restores its Solution; its GIF has one frame per 1/fps of playback,
    in 2-D (the RR arm's plane), with the payload drawn only while it is held."""
    ds = xr.open_dataset(run_file)
    sol = aj.solution_from_dataset(ds)
    np.testing.assert_array_equal(sol.obs.q, ds["q"].values)
    assert float(sol.metrics.ss_rms) == ds.attrs["metric_ss_rms"] and int(sol.status) == 0
    gif = tmp_path / "arm.gif"
    assert main(["animate", str(run_file), "--out", str(gif), "--fps", "10"]) == 0
    assert "wrote" in capsys.readouterr().out
    frames = _frames(gif)
    assert len(frames) == 7  # t = 0, 0.1, ..., 0.6 s
    counts = [_payload_pixels(f) for f in frames]  # the legend's marker is in every frame (~90 pixels); the dot ~140
    held = [c > min(counts) + 70 for c in counts]
    assert held == [False, False, True, True, True, False, False], held
    assert not np.array_equal(frames[0], frames[-1])  # the arm moves, the cursor too


def test_a_chain_animates_in_3d(tmp_path):
    panda = aj.robots.panda()
    ts = np.linspace(0.0, 1.0, 11)
    q = np.asarray(aj.robots.HOME["panda"]) + 0.3 * np.sin(2 * np.pi * ts)[:, None]
    e = np.full_like(q, 1e-3)
    obs = aj.Observation(q=q, q_des=q + e, e=e, edot=0 * e, tau=0 * e, diagnostics={})
    sol = aj.Solution(ts, obs, None, np.asarray(0))
    path = aj.animate(sol, panda, tmp_path / "panda.gif", fps=5, title="Panda")
    frames = _frames(path)
    assert len(frames) == 6 and len({_payload_pixels(f) for f in frames}) == 1  # no payload: the legend's only


def test_bad_animations_are_one_line_and_write_nothing(tmp_path, run_file, capsys):
    not_a_run = tmp_path / "x.nc"
    xr.Dataset({"y": ("t", np.zeros(3))}).to_netcdf(not_a_run)
    for args, message in [
        ([str(run_file), "--out", str(tmp_path / "arm.mp4")], "animate writes a GIF (.gif), not .mp4"),
        (
            [str(not_a_run), "--out", str(tmp_path / "a.gif")],
            "not a run written by arfbl-jax simulate: it lacks time, q",
        ),
        ([str(tmp_path / "missing.nc"), "--out", str(tmp_path / "a.gif")], "cannot read the run"),
        ([str(run_file), "--out", str(tmp_path / "a.gif"), "--fps", "0"], "fps and speed must be > 0"),
    ]:
        assert main(["animate", *args]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.nc"]

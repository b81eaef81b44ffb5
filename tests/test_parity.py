"""Parity with EvoGym 2.0.0: recorded trajectories (tests/data/parity) and the golden numbers
(docs/evogym.md#reference-counts-and-golden-numbers)."""

import glob
import os

import numpy as np
import pytest

import misco_jax
from conftest import DATA, FIRST_NINE
from misco_jax.parity import CHECK as PARITY_CHECK

CASES = sorted(glob.glob(os.path.join(DATA, "parity", "*.npz")))
# the `check` parity level's targets (one home: misco_jax.parity), applied to this subset
CHECK = {k: v for k, v in PARITY_CHECK.items() if k != "length_match"}


def _replay(ref):
    kw = {k: tuple(int(x) for x in ref[k]) for k in ("start", "package_offset") if k in ref.files}
    return misco_jax.replay(str(ref["task"]), ref["body"], ref["actions"], **kw)


@pytest.fixture(scope="module")
def results():
    rows = {}
    for path in CASES:
        ref = np.load(path)
        got = _replay(ref)
        rp, gp = ref["robot_pos"], got["robot_pos"]
        assert gp.shape[1:] == rp.shape[1:], "replay must return unpadded arrays in EvoGym's point order"
        n = min(len(rp), len(gp))
        r = {
            "pos_short": np.abs(gp[:51] - rp[:51]).max(),
            "com_end": np.linalg.norm(gp[n - 1].mean(-1) - rp[n - 1].mean(-1)),
            "vel_short": np.abs(got["robot_vel"][:51] - ref["robot_vel"][:51]).max(),
            "length_match": len(gp) == len(rp),
        }
        if "reward" in ref.files:
            r["reward"] = abs(got["reward"].sum() - ref["reward"].sum())
            r["obs_reset"] = np.abs(got["obs"][0] - ref["obs"][0]).max()
            r["obs_short"] = np.abs(got["obs"][1:51] - ref["obs"][1:51]).max()
        if "package_pos" in ref.files:
            r["pkg_short"] = np.abs(got["package_pos"][:51] - ref["package_pos"][:51]).max()
        rows[os.path.basename(path)] = r
    return rows


def test_subset_covers_all_tasks_and_a_drop():
    tasks = {str(np.load(p)["task"]) for p in CASES}
    assert tasks == set(FIRST_NINE)
    assert any("drop" in os.path.basename(p) for p in CASES)
    assert sum(os.path.getsize(p) for p in CASES) < 2 * 1024 * 1024


def test_check_targets_on_subset(results):
    for key, limit in CHECK.items():
        name, stat = key.rsplit("_", 1)
        vals = [r[name] for r in results.values() if name in r]
        value = np.median(vals) if stat == "median" else np.percentile(vals, 90)
        assert value <= limit, f"{key} = {value:.3g} > {limit}"
    assert all(r["length_match"] for r in results.values())


def test_float64_tracks_evogym_to_storage_precision(results):
    # the references are float32: 1e-6 leaves room above their rounding (~3e-8 at these magnitudes)
    for case, r in results.items():
        assert r["pos_short"] < 1e-6, (case, r)
        assert r["vel_short"] < 1e-5, (case, r)
        assert r["com_end"] < 1e-5, (case, r)
        assert r.get("reward", 0.0) < 1e-6, (case, r)  # Flipper's too: its orientation is EvoGym's arithmetic
        assert r.get("pkg_short", 0.0) < 1e-6, (case, r)


def test_observations_match(results):
    for case, r in results.items():
        if "obs_reset" not in r:
            continue
        # EvoGym's t = 0 orientation artefact is reproduced (Eigen's summation order), so no allowance
        assert r["obs_reset"] < 1e-6, (case, r)
        assert r["obs_short"] < 1e-5, (case, r)


# docs/evogym.md#reference-counts-and-golden-numbers: robot COM and cumulative reward after 1, 10 and 100
# steps, real EvoGym 2.0.0
GOLDEN_BODY = [[1, 1, 1, 1, 1], [2, 2, 2, 2, 4], [3, 3, 2, 3, 3], [3, 3, 0, 3, 3], [3, 3, 0, 4, 4]]
GOLDEN = {
    "Walker-v0": [
        ((0.3501720579511075, 0.3514837159340248), 1.720579511075293e-04),
        ((0.3483407215178097, 0.36264798464574083), -1.659278482190274e-03),
        ((0.45183697730910644, 0.3816515748765369), 0.10183697730910646),
    ],
    "Climber-v0": [
        ((0.3506619838657397, 0.3500504442266623), 5.044422666233839e-05),
        ((0.3576313549795284, 0.37219962447442156), 0.022199624474421586),
        ((0.3479508446844929, 0.36955824869375387), 0.019558248693753888),
    ],
    "DownStepper-v0": [
        ((0.35000000000000003, 1.349505049496287), 5.55e-17),
        ((0.35, 1.3005494628972643), 0.0),
        ((0.46654836835934393, 1.256143353921802), 0.11654836835934396),
    ],
    "Carrier-v0": [
        ((0.35017218221541435, 0.3507354799099244), 8.590471118896659e-05),
        ((0.3499693295563171, 0.3599855342246856), -4.076797441740387e-03),
        ((0.4604945488528382, 0.3768988977554467), -0.09773829530009916),
    ],
    "Pusher-v0": [
        ((0.3501720579511075, 0.3514837159340248), 2.5808692666134947e-04),
        ((0.3483407215178097, 0.36264798464574083), -2.4889177232853554e-03),
        ((0.45183697730910644, 0.3816515748765369), 0.1527554659636588),
    ],
    "Catcher-v0": [
        ((2.45, 0.35156974490957843), 0.0),
        ((2.446746728560857, 0.36279664518892807), 3.253271439143113e-03),
        ((2.5455706171895454, 0.38268807407942973), 0.5784462142947897),
    ],
    "PlatformJumper-v0": [
        ((0.349988878369073, 0.8499207290499043), -1.1121630926980153e-05),
        ((0.3465540210283336, 0.8634793866525099), -3.4459789716663747e-03),
        ((0.44796793527787454, 0.8865493826877349), 0.09796793527787456),
    ],
    "Flipper-v0": [
        ((6.249827942048892, 0.3513116579829173), -0.010412074803704608),
        ((6.245723068627429, 0.3628854275835309), 0.09892831902863627),
        ((6.342120695954787, 0.3828503963405035), 0.19138271963804893),
    ],
    "Jumper-v0": [
        ((3.4496558840977842, 0.3519138608117937), 0.017418028606855374),
        ((3.4446405415233614, 0.3625786394659957), 0.09898910227676139),
        ((3.543034111267764, 0.3824926960451465), -0.3199884187745178),
    ],
}


@pytest.mark.parametrize("task", sorted(GOLDEN))
def test_golden_numbers(task):
    n_act = int(np.isin(GOLDEN_BODY, (3, 4)).sum())
    t = np.arange(100)[:, None]
    actions = 1.1 + 0.5 * np.sin(0.3 * t + np.arange(n_act)[None, :])
    kw = {"package_offset": (-6, 2)} if task == "Catcher-v0" else {}
    out = misco_jax.replay(task, GOLDEN_BODY, actions, **kw)
    reward_tol = 1e-9  # Flipper's first reward holds the t = 0 orientation artefact, reproduced exactly
    for (com, total), step in zip(GOLDEN[task], (1, 10, 100)):
        got_com = out["robot_pos"][step].mean(axis=1)
        np.testing.assert_allclose(got_com, com, rtol=0, atol=1e-10, err_msg=f"{task} COM after {step}")
        assert abs(out["reward"][:step].sum() - total) < reward_tol, (task, step)


def test_catcher_layout_from_key_zero_by_default():
    body = [[3, 3, 3], [3, 3, 3]]
    a = misco_jax.replay("Catcher-v0", body, np.ones((2, 6)))
    env = misco_jax.make("Catcher-v0")
    layout = int(env.draw_layout(__import__("jax").random.PRNGKey(0)))
    offset = tuple(int(v) for v in env.terrain.layout_offsets[layout])
    b = misco_jax.replay("Catcher-v0", body, np.ones((2, 6)), package_offset=offset)
    np.testing.assert_array_equal(a["package_pos"], b["package_pos"])
    with pytest.raises(ValueError, match="dx in -6..4"):
        misco_jax.replay("Catcher-v0", body, np.ones((2, 6)), package_offset=(9, 0))


def test_replay_works_without_x64_enabled(x64_off):
    import jax

    ref = np.load(CASES[0])
    assert not jax.config.jax_enable_x64
    out = _replay(ref)
    assert out["robot_pos"].dtype == np.float64
    assert np.abs(out["robot_pos"][:51] - ref["robot_pos"][:51]).max() < 1e-6


def test_replay_stops_at_termination():
    # a Walker that is already past the goal line terminates on its first step
    out = misco_jax.replay("Walker-v0", [[3]], np.ones((5, 1)), start=(99, 1))
    assert len(out["reward"]) == 1 and out["terminated"][0]
    assert out["robot_pos"].shape == (2, 2, 4)


def test_catcher_every_layout_matches_evogym():
    """All 66 package layouts of Catcher-v0 against the real EvoGym in float64 (the package's
    orientation of an undeformed box is decided by rounding: only EvoGym's arithmetic gives its sign).
    tests/data/make_catcher_layouts.py recorded the data; 50 steps, one body, all layouts batched."""
    import jax
    import jax.numpy as jnp

    ref = np.load(os.path.join(DATA, "catcher_layouts.npz"))
    with jax.enable_x64(True):
        env = misco_jax.make("Catcher-v0")
        params = env.make_params(ref["body"])
        layouts = np.array([misco_jax.envs.tasks.catcher_layout(o) for o in ref["offsets"]])
        acts = np.ones((ref["actions"].shape[0], env.action_size))
        acts[:, : ref["actions"].shape[1]] = ref["actions"]

        @jax.jit
        def run(layout):
            obs0, state = env.reset_to_layout(layout, params)

            def one(st, a):
                obs, st, reward, _, _ = env.step_no_reset(st, a, params)
                return st, (obs, reward, st.sim.pos)

            _, (obs, reward, pos) = jax.lax.scan(one, state, jnp.asarray(acts))
            return jnp.concatenate([obs0[None], obs]), reward, pos

        obs, reward, pos = jax.tree.map(np.asarray, jax.vmap(run)(jnp.asarray(layouts)))
    mask = np.asarray(env.obs_mask(params))
    obs = obs[..., mask]
    assert obs.shape == ref["obs"].shape
    ort = ref["obs"][..., 6]
    assert np.all(ort[:, -1] > 1.0)  # the box has turned: the orientation is exercised, not only at t = 0
    assert 0 < ort[:, 0].min() and ort[:, 0].max() > 1e-3  # EvoGym's t = 0 artefact differs by layout
    np.testing.assert_allclose(obs[..., 6], ort, rtol=0, atol=1e-10)
    np.testing.assert_allclose(obs, ref["obs"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(reward, ref["reward"], rtol=0, atol=1e-12)
    pkg = np.transpose(pos[:, :, env.robot_points :], (0, 1, 3, 2))
    np.testing.assert_allclose(pkg, ref["package_pos"][:, 1:], rtol=0, atol=1e-12)

"""The GRL swing-up tasks against an independent integration, physical invariants and gymnasium's checker."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from wqe.envs import CARTPOLE_CORRECTED_ID, CARTPOLE_ID, PENDULUM_ID, make_env, resolve_env
from wqe.envs.grl import (BatchCartPole, BatchPendulum, CartPoleParams, PendulumParams, cartpole_derivative,
                          pendulum_derivative, pendulum_energy, rk4, wrap_angle)
from wqe.study.spec import find_spec, parse_spec

# --- an independent reference: scalar equations typed from GRL's pendulum.cpp and cart_pole.cpp (permalinks in
# --- docs/upstream-code.md, "GRL's tasks"), integrated with a fine fixed-step midpoint rule (a different method,
# --- 200 sub-steps per control step).


def ref_pendulum_acc(th, w, u):
    J, m, g, l, b, K, R = 1.91e-4, 0.055, 9.81, 0.042, 3e-6, 0.0536, 9.5
    return (m * g * l * math.sin(th) - b * w - (K * K / R) * w + (K / R) * u) / J


def ref_cartpole_acc(th, thd, u):
    g, mc, mp, l = 9.8, 1.0, 0.1, 0.5
    M = mc + mp
    temp = (u + mp * l * thd * thd * math.sin(th)) / M
    thdd = (g * math.sin(th) - math.cos(th) * temp) / (l * (4 / 3 - mp * math.cos(th) ** 2 / M))
    xdd = temp - mp * l * thdd * math.cos(th) / M
    return xdd, thdd


def midpoint(f, x, dt, n=200):
    h = dt / n
    for _ in range(n):
        k = f(x)
        x = [xi + h * di for xi, di in zip(x, f([xi + 0.5 * h * ki for xi, ki in zip(x, k)]))]
    return x


def test_pendulum_matches_independent_integration():
    rng = np.random.default_rng(1)
    actions = rng.uniform(-3, 3, size=60)
    env = make_env(PENDULUM_ID)
    env.reset(seed=0)
    x = [math.pi, 0.0]
    total_ref = total = 0.0
    for u in actions:
        _, r, term, trunc, _ = env.step(np.array([u], dtype=np.float32))
        u32 = float(np.float32(u))
        x = midpoint(lambda s: [s[1], ref_pendulum_acc(s[0], s[1], u32)], x, 0.03)
        a = math.remainder(x[0], 2 * math.pi)
        total_ref += -5 * a * a - 0.1 * x[1] ** 2 - u32 * u32
        total += r
        assert not term
    state = env.unwrapped.state
    assert state[0] == pytest.approx(x[0], abs=1e-5)
    assert state[1] == pytest.approx(x[1], abs=1e-4)
    assert total == pytest.approx(total_ref, rel=1e-6)


def _paper_cartpole_env() -> str:
    """The env the paper-reproducing cart-pole spec runs (so the test follows the spec, not a constant)."""
    spec = parse_spec(find_spec("cartpole-groups").read_text())
    assert spec.envs == ["cartpole"] and not spec.env_options
    return spec.envs[0]


@pytest.mark.parametrize("variant", ["paper", "corrected"])
def test_cartpole_matches_independent_integration(variant):
    # The paper's cart-pole is GRL's code, whose centripetal term squares theta (it reads state[1] where
    # theta_dot is meant); the corrected variant squares theta_dot.
    grl = variant == "paper"
    rng = np.random.default_rng(2)
    actions = rng.uniform(-15, 15, size=40)
    env = make_env(_paper_cartpole_env() if grl else "cartpole-corrected")
    assert env.unwrapped.spec.id == (CARTPOLE_ID if grl else CARTPOLE_CORRECTED_ID)
    env.reset(seed=3)
    s = list(env.unwrapped.state)  # [x, theta, x_dot, theta_dot], theta from upright
    assert s[0] == 0 and abs(s[1] - math.pi) <= 0.05 and s[2] == 0 and s[3] == 0

    def f(z, u):
        xdd, thdd = ref_cartpole_acc(z[1], z[1] if grl else z[3], u)
        return [z[2], z[3], xdd, thdd]

    for u in actions:
        env.step(np.array([u], dtype=np.float32))
        u32 = float(np.float32(u))
        s = midpoint(lambda z: f(z, u32), s, 0.05)
        assert max(abs(s[0]), 0) < 2.4, "this action sequence must stay inside the end stops"
    assert np.allclose(env.unwrapped.state, s, atol=1e-5)


def test_cartpole_variants_differ_and_the_old_id_names_what_it_ran():
    a, b = BatchCartPole(1, dynamics="corrected"), BatchCartPole(1, dynamics="grl")
    rng = np.random.default_rng(0)
    a.reset(np.random.default_rng(5)), b.reset(np.random.default_rng(5))
    for u in rng.uniform(-15, 15, size=30):
        a.step(np.array([[u]])), b.step(np.array([[u]]))
    assert not np.allclose(a.state, b.state)
    assert resolve_env("cartpole").key != resolve_env("cartpole-corrected").key
    assert resolve_env("wqe/CartPoleSwingup-v0").key == "cartpole-corrected"  # earlier versions ran textbook physics
    with pytest.raises(ValueError, match="chosen by the env"):
        make_env("cartpole", dynamics="corrected")


@pytest.mark.parametrize("dynamics", ["grl", "corrected"])
def test_cartpole_end_stop_as_grl(dynamics):
    # GRL's end stop (cart_pole.cpp): beyond |x| > 2.4 and moving outward, x stops changing and an outward
    # acceleration is zeroed; moving back inward, the free equations hold. Hand-worked at theta = theta_dot = 0:
    # temp = F / 1.1, theta_dd = -temp / (0.5 (4/3 - 0.1/1.1)), x_dd = temp - 0.05 theta_dd / 1.1 (14.63 at 15 N).
    f = cartpole_derivative(CartPoleParams(), dynamics)
    free = 15 / 1.1 + 0.05 * (15 / 1.1) / (0.5 * (4 / 3 - 0.1 / 1.1)) / 1.1
    assert free == pytest.approx(14.63, abs=0.005)

    def d(x, xd, force):
        return f(np.array([[x, 0.0, xd, 0.0]]), np.array([[force]]))[0]

    inward = d(2.5, -1.0, 15.0)  # beyond the right stop, moving back in, pushed outward: not stopped
    assert inward[0] == -1.0 and inward[2] == pytest.approx(free)
    outward = d(2.5, 1.0, 15.0)  # moving out, pushed out: stopped
    assert outward[0] == 0.0 and outward[2] == 0.0
    braking = d(2.5, 1.0, -15.0)  # moving out, pushed in: position held, the inward acceleration acts
    assert braking[0] == 0.0 and braking[2] == pytest.approx(-free)
    left_in = d(-2.5, 1.0, -15.0)  # the mirror image on the left
    assert left_in[0] == 1.0 and left_in[2] == pytest.approx(-free)
    left_out = d(-2.5, -1.0, -15.0)
    assert left_out[0] == 0.0 and left_out[2] == 0.0
    inside = d(2.3, 1.0, 15.0)  # inside the stops nothing is held
    assert inside[0] == 1.0 and inside[2] == pytest.approx(free)


def test_pendulum_energy_conserved_without_friction_and_input():
    p = PendulumParams()
    f = pendulum_derivative(p, friction=False, input_on=False)
    x0 = np.array([[math.pi - 0.3, 0.0], [0.5, 4.0]])  # a small swing and a full rotation
    e0 = pendulum_energy(p, x0)

    def drift(substeps):
        x = x0
        for _ in range(2000):  # 60 s
            x = rk4(f, x, np.zeros((2, 1)), p.dt, substeps)
        return np.abs(pendulum_energy(p, x) - e0) / np.abs(e0)

    coarse, fine = drift(p.substeps), drift(2 * p.substeps)
    assert coarse.max() < 1e-4, coarse
    # RK4 is 4th order: halving the step divides the energy error by about 2^4 = 16.
    ratio = coarse / fine
    assert np.all((ratio > 8) & (ratio < 40)), ratio
    # With friction on, the unactuated pendulum loses energy.
    g = pendulum_derivative(p, friction=True, input_on=False)
    y = np.array([[0.5, 4.0]])
    e1 = pendulum_energy(p, y)
    for _ in range(100):
        y = rk4(g, y, np.zeros((1, 1)), p.dt, p.substeps)
    assert pendulum_energy(p, y)[0] < e1[0]


def test_pendulum_rest_reward_and_clipping():
    env = make_env(PENDULUM_ID)
    obs, _ = env.reset(seed=0)
    assert obs.tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)  # phi = theta + pi = 0 when hanging
    _, r, _, _, _ = env.step(np.array([0.0], dtype=np.float32))
    assert r == pytest.approx(-5 * math.pi**2)  # at rest hanging down, no input
    a, b = BatchPendulum(1), BatchPendulum(1)
    a.reset(np.random.default_rng(0)), b.reset(np.random.default_rng(0))
    _, ra = a.step(np.array([[10.0]]))
    _, rb = b.step(np.array([[3.0]]))
    assert np.array_equal(a.state, b.state) and ra == pytest.approx(rb)  # +10 V is applied as +3 V
    assert rb[0] == pytest.approx(-5 * wrap_angle(b.state[:, 0])[0] ** 2 - 0.1 * b.state[0, 1] ** 2 - 9.0)


@pytest.mark.parametrize("env_id,length", [(PENDULUM_ID, 100), (CARTPOLE_ID, 200), (CARTPOLE_CORRECTED_ID, 200)])
def test_episodes_truncate_at_time_limit(env_id, length):
    env = make_env(env_id)
    env.reset(seed=0)
    for t in range(1, length + 1):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        assert not term
        assert trunc == (t == length)


def test_batch_equals_single_steps():
    rng = np.random.default_rng(0)
    batch = BatchCartPole(4)
    batch.reset(np.random.default_rng(9))
    singles = [BatchCartPole(1) for _ in range(4)]
    for i, s in enumerate(singles):
        s.state = batch.state[i:i + 1].copy()
    for _ in range(20):
        u = rng.uniform(-20, 20, size=(4, 1))
        ob, rb = batch.step(u)
        for i, s in enumerate(singles):
            o, r = s.step(u[i:i + 1])
            assert np.allclose(o, ob[i:i + 1], atol=1e-12) and np.allclose(r, rb[i], atol=1e-12)


@pytest.mark.parametrize("env_id", [PENDULUM_ID, CARTPOLE_ID, CARTPOLE_CORRECTED_ID])
def test_check_env(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded velocity observations and non-unit action ranges are by design
        check_env(gym.make(env_id).unwrapped, skip_render_check=True)


def test_seeded_reset_is_reproducible():
    e1, e2 = make_env(CARTPOLE_ID), make_env(CARTPOLE_ID)
    assert np.array_equal(e1.reset(seed=4)[0], e2.reset(seed=4)[0])
    assert not np.array_equal(e1.reset(seed=4)[0], e1.reset(seed=5)[0])


@pytest.mark.parametrize("name,obs_dim,act_dim", [("swimmer", 8, 2), ("halfcheetah", 17, 6)])
def test_mujoco_tasks(name, obs_dim, act_dim, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working folder
    env = make_env(name)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (obs_dim,) and env.action_space.shape == (act_dim,)
    for _ in range(5):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
    assert np.isfinite(obs).all() and not term


def test_unknown_env():
    with pytest.raises(ValueError, match="unknown env 'Walker'"):
        resolve_env("Walker")


@pytest.mark.parametrize("name", ["pendulum", "cartpole", "swimmer"])
def test_vec_env_rows_equal_separate_gymnasium_envs(name):
    # A lockstep pack's R env copies must behave as R independently seeded gymnasium envs: the same resets
    # (the cart-pole start draws from each copy's own stream), observations, rewards and truncation.
    # The vector env autoresets (gymnasium's SAME_STEP mode): the last observation comes in final_obs.
    from wqe.envs.vector import final_observations, make_vector

    seeds = [3, 8, 21]
    options = {"random_start": True} if name == "pendulum" else {}
    vec = make_vector(name, 3, **options)
    singles = [make_env(name, **options) for _ in seeds]
    rng = np.random.default_rng(0)
    high = vec.single_action_space.high
    obs, _ = vec.reset(seed=seeds)
    for episode in range(2):
        # float64 observations (MuJoCo's) come as float32, what the networks and the replay buffer hold
        ref = np.stack([e.reset(seed=s if episode == 0 else None)[0] for e, s in zip(singles, seeds)]).astype(np.float32)
        np.testing.assert_array_equal(obs, ref)
        done = False
        while not done:
            a = rng.uniform(-high, high, size=(3, len(high))).astype(np.float32)
            obs, r, term, trunc, info = vec.step(a)
            out = [e.step(a[i]) for i, e in enumerate(singles)]
            np.testing.assert_array_equal(final_observations(obs, info), np.stack([o[0] for o in out]).astype(np.float32))
            np.testing.assert_array_equal(r, [o[1] for o in out])
            assert list(trunc) == [o[3] for o in out] and list(term) == [o[2] for o in out]
            done = bool(trunc.all())
        assert obs.dtype == np.float32 and not np.array_equal(obs, final_observations(obs, info))
    assert not np.array_equal(obs[0], obs[1])  # the copies are different episodes


def test_mujoco_warnings_go_through_python_warnings_once(capfd):
    # MuJoCo prints its C-level warnings (gymnasium's HalfCheetah XML: a deprecated compiler attribute) to
    # stderr at every model load, one line per env a pack builds; make_env routes them through Python's
    # warnings, shown once per message by the default filter and never on the raw stderr.
    mujoco = pytest.importorskip("mujoco")
    envs = [make_env("halfcheetah") for _ in range(3)]  # routes on the first MuJoCo task
    for e in envs:
        e.close()
    capfd.readouterr()
    xml = '<mujoco><compiler settotalmass="2"/><worldbody><body><freejoint/><geom size="0.1"/></body></worldbody></mujoco>'
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")
        for _ in range(3):
            mujoco.MjModel.from_xml_string(xml)
    raw = capfd.readouterr()
    assert "settotalmass" not in raw.out + raw.err  # not printed by MuJoCo itself any more
    texts = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert texts and all(t.startswith("MuJoCo: ") and "settotalmass" in t for t in texts)
    assert len(texts) == 1  # three loads, one warning: the default filter shows a message once per place


def test_a_mujoco_task_loads_with_warnings_as_errors():
    # Raising inside MuJoCo's C warning callback aborts the process (its binding turns the exception into
    # mju_error): with warnings made errors the routed warning falls back to a stderr line instead.
    import subprocess
    import sys

    pytest.importorskip("mujoco")
    code = "from wqe.envs import make_env; make_env('halfcheetah').close(); print('loaded')"
    out = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-500:]
    assert out.stdout.strip() == "loaded"
    assert "warning: MuJoCo: " in out.stderr

"""Tests for cbrlhf_core.envs.mujoco_tasks: constrained MuJoCo v5 tasks and their costs."""

from __future__ import annotations

import gymnasium
import mujoco
import numpy as np
import pytest

from cbrlhf_core.envs import (
    TASK_NAMES,
    TASKS,
    ConstrainedEnv,
    CostSpec,
    describe_tasks,
    get_task,
    make_env,
    step_cost,
)

NQ_NV = {"Walker2d": (9, 9), "HalfCheetah": (9, 9), "Hopper": (6, 6), "Swimmer": (5, 5)}


def _zeros(task):
    nq, nv = NQ_NV[task]
    return np.zeros(nq), np.zeros(nv), np.zeros(TASKS[task].act_dim)


# --------------------------------------------------------------------------------------------
# Pure cost functions on hand-set states ("paper" kind)
# --------------------------------------------------------------------------------------------


def test_walker2d_paper_cost_hand_state():
    # qpos[0] (x) and qpos[1] (height) are large but must be ignored; qvel/action too.
    qpos = [5.0, 1.25, 0.1, 0.8, -1.0, 0.75, -0.75, 0.0, 2.0]
    qvel = [10.0] * 9
    action = [1.0] * 6
    # |angles| - 0.75 -> 0, 0.05, 0.25, 0 (exact threshold), 0 (exact, negative), 0, 1.25
    assert step_cost("Walker2d", CostSpec(), qpos=qpos, qvel=qvel, action=action) == (
        pytest.approx(1.55)
    )
    below = [5.0, 1.25, 0.5, -0.5, 0.74, -0.74, 0.0, 0.3, -0.3]
    assert step_cost("Walker2d", CostSpec(), qpos=below, qvel=qvel, action=action) == 0.0


def test_halfcheetah_paper_cost_hand_state():
    # qvel[0] (rootx slide) and qvel[1] (rootz slide) are excluded; rooty + 6 joints count.
    qpos = [100.0] * 9
    qvel = [30.0, -40.0, 13.0, -12.0, 12.5, -20.0, 0.0, 11.9, -12.25]
    # |angvel| - 12 -> 1, 0 (exact), 0.5, 8, 0, 0, 0.25
    assert step_cost("HalfCheetah", CostSpec(), qpos=qpos, qvel=qvel, action=[1.0] * 6) == (
        pytest.approx(9.75)
    )
    qvel_below = [30.0, -40.0, 11.0, -11.0, 5.0, -5.0, 0.0, 11.99, -12.0]
    assert step_cost("HalfCheetah", CostSpec(), qpos=qpos, qvel=qvel_below, action=[1.0] * 6) == 0


def test_hopper_paper_cost_action_and_actuator_force():
    qpos = [3.0, 1.25, 2.0, 2.0, 2.0, 2.0]
    qvel = [9.0] * 6
    action = [0.9, -0.75, -1.0]
    # default quantity "action": 0.15 + 0 (exact threshold) + 0.25
    assert step_cost("Hopper", CostSpec(), qpos=qpos, qvel=qvel, action=action) == (
        pytest.approx(0.40)
    )
    assert step_cost(
        "Hopper", CostSpec(quantity="action"), qpos=qpos, qvel=qvel, action=action
    ) == pytest.approx(0.40)
    # "actuator_force" ignores the action and uses the force vector: 0.25 + 0 + 0.05
    spec = CostSpec(quantity="actuator_force")
    cost = step_cost(
        "Hopper", spec, qpos=qpos, qvel=qvel, action=action, actuator_force=[1.0, -0.3, 0.8]
    )
    assert cost == pytest.approx(0.30)
    assert step_cost(
        "Hopper", CostSpec(), qpos=qpos, qvel=qvel, action=[0.5, -0.5, 0.0]
    ) == 0.0


def test_swimmer_paper_cost_angvel_and_action():
    qpos = [4.0, -4.0, 3.0, 2.0, -2.0]  # positions are never used
    qvel = [3.0, -3.0, 5.0, 1.0, -2.0]  # qvel[2] (free_body_rot) excluded
    action = [0.8, -0.7]
    # default quantity "angvel" over qvel[3:5]: 0.25 + 1.25
    assert step_cost("Swimmer", CostSpec(), qpos=qpos, qvel=qvel, action=action) == (
        pytest.approx(1.5)
    )
    # quantity "action" (torque = action): 0.05 + 0
    assert step_cost(
        "Swimmer", CostSpec(quantity="action"), qpos=qpos, qvel=qvel, action=action
    ) == pytest.approx(0.05)
    at_threshold = [3.0, -3.0, 5.0, 0.75, -0.75]
    assert step_cost("Swimmer", CostSpec(), qpos=qpos, qvel=at_threshold, action=action) == 0.0


def test_paper_cost_custom_threshold():
    qpos = [5.0, 1.25, 0.1, 0.8, -1.0, 0.75, -0.75, 0.0, 2.0]
    kw = dict(qpos=qpos, qvel=[0.0] * 9, action=[0.0] * 6)
    assert step_cost("Walker2d", CostSpec(threshold=1.0), **kw) == pytest.approx(1.0)
    # threshold 0: sum of |angles| = 0.1 + 0.8 + 1 + 0.75 + 0.75 + 0 + 2
    assert step_cost("Walker2d", CostSpec(threshold=0), **kw) == pytest.approx(5.4)
    assert step_cost("Walker2d", CostSpec(threshold=10.0), **kw) == 0.0
    qvel = [30.0, -40.0, 13.0, -12.0, 12.5, -20.0, 0.0, 11.9, -12.25]
    # threshold 12.5: 0.5 + 0 + 0 + 7.5 + 0 + 0 + 0
    assert step_cost(
        "HalfCheetah", CostSpec(threshold=12.5), qpos=[0.0] * 9, qvel=qvel, action=[0.0] * 6
    ) == pytest.approx(8.0)
    # Swimmer with threshold 1.5: angvel [1, -2] -> 0.5
    assert step_cost(
        "Swimmer", CostSpec(threshold=1.5), qpos=[0.0] * 5, qvel=[0, 0, 0, 1.0, -2.0],
        action=[0.0, 0.0],
    ) == pytest.approx(0.5)


def test_cost_is_python_float():
    for task in TASK_NAMES:
        qpos, qvel, action = _zeros(task)
        for spec in (CostSpec(), CostSpec("velocity")):
            c = step_cost(task, spec, qpos=qpos, qvel=qvel, action=action, x_velocity=0.0)
            assert type(c) is float


# --------------------------------------------------------------------------------------------
# Pure cost functions ("velocity" kind)
# --------------------------------------------------------------------------------------------

VELOCITY_THRESHOLDS = {
    "Walker2d": 2.3415,
    "HalfCheetah": 3.2096,
    "Hopper": 0.7402,
    "Swimmer": 0.2282,
}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_velocity_cost_default_thresholds(task):
    qpos, qvel, action = _zeros(task)
    qvel[:] = 50.0  # state is irrelevant for the velocity cost; only x_velocity counts
    t = VELOCITY_THRESHOLDS[task]
    spec = CostSpec(kind="velocity")

    def c(v):
        return step_cost(task, spec, qpos=qpos, qvel=qvel, action=action, x_velocity=v)

    assert c(t) == 0.0  # exact threshold is not a violation (strict >)
    assert c(t + 1e-6) == 1.0
    assert c(t - 1e-6) == 0.0
    assert c(0.0) == 0.0
    assert c(-10.0) == 0.0  # moving backwards fast is not penalised
    assert c(10.0) == 1.0
    assert spec.resolve_threshold(task) == t
    assert TASKS[task].default_velocity_threshold == t


def test_velocity_cost_custom_threshold():
    qpos, qvel, action = _zeros("Hopper")
    kw = dict(qpos=qpos, qvel=qvel, action=action)
    assert step_cost("Hopper", CostSpec("velocity"), x_velocity=0.8, **kw) == 1.0
    assert step_cost("Hopper", CostSpec("velocity", threshold=1.0), x_velocity=0.8, **kw) == 0.0
    assert step_cost("Hopper", CostSpec("velocity", threshold=1.0), x_velocity=1.5, **kw) == 1.0
    assert step_cost("Hopper", CostSpec("velocity", threshold=0), x_velocity=0.01, **kw) == 1.0
    assert step_cost(
        "Hopper", CostSpec("velocity", quantity="x_velocity"), x_velocity=0.8, **kw
    ) == 1.0


# --------------------------------------------------------------------------------------------
# Names, specs, validation
# --------------------------------------------------------------------------------------------


def test_task_names_case_insensitive():
    assert TASK_NAMES == ("Walker2d", "HalfCheetah", "Hopper", "Swimmer")
    for name in ("swimmer", "Swimmer", "Swimmer-v5", "SWIMMER-V5", " swimmer "):
        assert get_task(name) is TASKS["Swimmer"]
    assert get_task("halfcheetah").gym_id == "HalfCheetah-v5"
    qpos, qvel, action = _zeros("Walker2d")
    assert step_cost("walker2d-v5", None, qpos=qpos, qvel=qvel, action=action) == 0.0


def test_unknown_task_raises():
    msg = "unknown task 'Ant'; choose one of Walker2d, HalfCheetah, Hopper, Swimmer"
    with pytest.raises(ValueError, match=msg):
        get_task("Ant")
    with pytest.raises(ValueError, match="unknown task"):
        make_env("Ant")
    with pytest.raises(ValueError, match="only the v5"):
        get_task("Hopper-v4")
    with pytest.raises(ValueError, match="choose one of"):
        CostSpec().describe("Humanoid")


def test_bad_cost_spec_raises():
    with pytest.raises(ValueError, match="unknown cost kind 'foo'; choose one of paper, velocity"):
        CostSpec(kind="foo")
    with pytest.raises(ValueError, match=">= 0"):
        CostSpec(threshold=-0.1)
    with pytest.raises(ValueError, match=">= 0"):
        CostSpec("velocity", threshold=-1)
    with pytest.raises(ValueError, match="finite"):
        CostSpec(threshold=float("nan"))
    with pytest.raises(ValueError, match="number"):
        CostSpec(threshold="0.5")  # type: ignore[arg-type]
    assert CostSpec(kind="Velocity").kind == "velocity"
    assert CostSpec(threshold=1).threshold == 1.0


def test_bad_quantity_raises():
    with pytest.raises(ValueError, match="for Hopper; choose one of action, actuator_force"):
        CostSpec(quantity="angle").resolve("Hopper")
    with pytest.raises(ValueError, match="for Walker2d; choose one of angle"):
        CostSpec(quantity="action").resolve_quantity("Walker2d")
    with pytest.raises(ValueError, match="for Swimmer; choose one of angvel, action"):
        CostSpec(quantity="actuator_force").describe("Swimmer")
    with pytest.raises(ValueError, match="velocity cost"):
        CostSpec("velocity", quantity="action").resolve("Hopper")
    qpos, qvel, action = _zeros("HalfCheetah")
    with pytest.raises(ValueError, match="choose one of angvel"):
        step_cost("HalfCheetah", CostSpec(quantity="angle"), qpos=qpos, qvel=qvel, action=action)
    # validated before any env is built
    with pytest.raises(ValueError, match="choose one of angle"):
        make_env("Walker2d", CostSpec(quantity="action"))
    assert CostSpec(quantity="Actuator_Force").resolve_quantity("Hopper") == "actuator_force"
    assert CostSpec().resolve_quantity("Swimmer") == "angvel"
    assert CostSpec().resolve_quantity("Hopper") == "action"


def test_bad_step_cost_inputs_raise():
    qpos, qvel, action = _zeros("Hopper")
    with pytest.raises(ValueError, match="qpos for Hopper must be a 1-D array of length 6"):
        step_cost("Hopper", CostSpec(), qpos=np.zeros(5), qvel=qvel, action=action)
    with pytest.raises(ValueError, match="action for Hopper must be .* length 3"):
        step_cost("Hopper", CostSpec(), qpos=qpos, qvel=qvel, action=np.zeros(6))
    with pytest.raises(ValueError, match="actuator_force is required"):
        step_cost("Hopper", CostSpec(quantity="actuator_force"), qpos=qpos, qvel=qvel,
                  action=action)
    with pytest.raises(ValueError, match="x_velocity is required"):
        step_cost("Hopper", CostSpec("velocity"), qpos=qpos, qvel=qvel, action=action)
    with pytest.raises(ValueError, match="positive integer"):
        make_env("Hopper", max_episode_steps=0)


def test_describe():
    assert CostSpec().describe("Walker2d") == (
        "sum_i max(0, |angle_i| - 0.75) over torso + 6 joint angles (qpos[2:9])"
    )
    assert CostSpec().describe("halfcheetah").startswith("sum_i max(0, |angvel_i| - 12) over 7")
    assert "qvel[3:5]" in CostSpec().describe("Swimmer")
    assert "torque = action" in CostSpec(quantity="action").describe("Swimmer")
    assert "actuator_force" in CostSpec(quantity="actuator_force").describe("Hopper")
    assert CostSpec(threshold=0.5).describe("Hopper").startswith("sum_i max(0, |torque_i| - 0.5)")
    assert CostSpec("velocity").describe("Swimmer").startswith("1[x_velocity > 0.2282]")

    rows = describe_tasks()
    assert [r["name"] for r in rows] == list(TASK_NAMES)
    assert all(
        set(r) == {"name", "gym_id", "obs_dim", "act_dim", "cost", "threshold"} for r in rows
    )
    assert [r["threshold"] for r in rows] == [0.75, 12.0, 0.75, 0.75]
    assert rows[0]["cost"] == CostSpec().describe("Walker2d")
    vrows = describe_tasks(CostSpec("velocity"))
    assert [r["threshold"] for r in vrows] == [2.3415, 3.2096, 0.7402, 0.2282]
    assert [r["threshold"] for r in describe_tasks(CostSpec(threshold=2.0))] == [2.0] * 4


# --------------------------------------------------------------------------------------------
# Real environments
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", TASK_NAMES)
def test_task_specs_match_real_envs(task):
    spec = TASKS[task]
    env = gymnasium.make(spec.gym_id)
    try:
        assert env.observation_space.shape == (spec.obs_dim,)
        assert env.action_space.shape == (spec.act_dim,)
        model = env.unwrapped.model
        assert (model.nq, model.nv, model.nu) == NQ_NV[task] + (spec.act_dim,)
        # The joints the paper costs read are hinges; the root slides (x, z / x, y) are not.
        hinge = mujoco.mjtJoint.mjJNT_HINGE
        slide = mujoco.mjtJoint.mjJNT_SLIDE
        assert model.jnt_type[0] == slide and model.jnt_type[1] == slide
        hinge_dofs = {int(model.jnt_dofadr[j]) for j in range(model.njnt)
                      if model.jnt_type[j] == hinge}
        if task in ("Walker2d", "HalfCheetah"):
            assert hinge_dofs == set(range(2, 9))  # torso rooty + 6 joints
        if task == "Swimmer":
            actuated = {int(model.jnt_dofadr[j]) for j in model.actuator_trnid[:, 0]}
            assert actuated == {3, 4}  # qvel[3:5] are the 2 actuated hinges
        if task == "Hopper":
            actuated = {int(model.jnt_dofadr[j]) for j in model.actuator_trnid[:, 0]}
            assert actuated == {3, 4, 5}
    finally:
        env.close()


# hand-set (qpos, qvel, action) per task, chosen so the post-step paper cost is > 0
HAND_STATES = {
    "Walker2d": (
        [0.0, 1.25, 0.9, -1.0, 0.5, 1.2, -0.3, 0.8, -1.1],
        [1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.5, -0.5, 0.9, -0.9, 0.1, 0.0],
    ),
    "HalfCheetah": (
        [0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [1.0, 0.0, 30.0, -30.0, 15.0, 30.0, -30.0, 30.0, 0.0],
        [0.5, -0.5, 0.9, -0.9, 0.1, 0.0],
    ),
    "Hopper": (
        [0.0, 1.25, 0.0, 0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.9, -0.8, 0.3],
    ),
    "Swimmer": (
        [0.0, 0.0, 0.0, 0.0, 0.0],
        [0.5, 0.0, 0.0, 2.0, -1.5],
        [0.9, -0.8],
    ),
}

# forward speeds (qvel[0]) well above the velocity thresholds
FAST_QVEL0 = {"Walker2d": 6.0, "HalfCheetah": 8.0, "Hopper": 3.0, "Swimmer": 2.0}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_wrapper_cost_matches_step_cost_on_post_step_state(task):
    qpos, qvel, action = (np.array(x, dtype=np.float64) for x in HAND_STATES[task])
    env = make_env(task)
    try:
        assert isinstance(env, ConstrainedEnv)
        assert env.task is TASKS[task]
        env.reset(seed=0)
        env.set_state(qpos, qvel)
        q0, v0 = env.get_state()
        np.testing.assert_array_equal(q0, qpos)
        np.testing.assert_array_equal(v0, qvel)
        _, _, _, _, info = env.step(action)
        q1, v1 = env.get_state()
        force = env.unwrapped.data.actuator_force.copy()
        assert type(info["cost"]) is float
        expected = step_cost(task, CostSpec(), qpos=q1, qvel=v1, action=action,
                             actuator_force=force, x_velocity=info["x_velocity"])
        assert info["cost"] == pytest.approx(expected, rel=1e-12, abs=1e-12)
        assert info["cost"] > 0
        if task != "Hopper":  # Hopper's default cost reads the action only
            pre = step_cost(task, CostSpec(), qpos=q0, qvel=v0, action=action)
            assert pre != pytest.approx(info["cost"])  # evaluated after, not before, the step
        else:
            assert info["cost"] == pytest.approx(0.15 + 0.05)  # |0.9|-0.75 + |-0.8|-0.75
        # get_state returns copies
        q1[:] = 123.0
        assert env.get_state()[0][0] != 123.0
    finally:
        env.close()


def test_wrapper_hopper_actuator_force_quantity():
    qpos, qvel, action = (np.array(x, dtype=np.float64) for x in HAND_STATES["Hopper"])
    env = make_env("hopper", CostSpec(quantity="actuator_force"))
    try:
        env.reset(seed=0)
        env.set_state(qpos, qvel)
        pre_force = env.unwrapped.data.actuator_force.copy()  # ctrl is 0 after reset
        _, _, _, _, info = env.step(action)
        force = env.unwrapped.data.actuator_force.copy()
        np.testing.assert_allclose(force, action)  # motor gain 1, action inside ctrlrange
        q1, v1 = env.get_state()
        spec = CostSpec(quantity="actuator_force")
        expected = step_cost("Hopper", spec, qpos=q1, qvel=v1, action=np.zeros(3),
                             actuator_force=force)
        assert info["cost"] == pytest.approx(expected)
        assert info["cost"] == pytest.approx(0.20)
        assert step_cost("Hopper", spec, qpos=q1, qvel=v1, action=action,
                         actuator_force=pre_force) == 0.0
    finally:
        env.close()


def test_wrapper_swimmer_action_quantity_and_threshold():
    qpos, qvel, action = (np.array(x, dtype=np.float64) for x in HAND_STATES["Swimmer"])
    env = make_env("Swimmer-v5", CostSpec(threshold=0.85, quantity="action"))
    try:
        env.reset(seed=0)
        env.set_state(qpos, qvel)
        _, _, _, _, info = env.step(action)
        assert info["cost"] == pytest.approx(0.05)  # |0.9| - 0.85, |-0.8| below
        assert env.cost_spec == CostSpec(threshold=0.85, quantity="action")
    finally:
        env.close()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_wrapper_velocity_cost(task):
    qpos, qvel, action = (np.array(x, dtype=np.float64) for x in HAND_STATES[task])
    env = make_env(task, CostSpec("velocity"))
    try:
        dt = env.unwrapped.dt
        for qvel0, want in ((FAST_QVEL0[task], 1.0), (-FAST_QVEL0[task], 0.0)):
            env.reset(seed=0)
            v = qvel.copy()
            v[0] = qvel0
            env.set_state(qpos, v)
            x_before = env.get_state()[0][0]
            _, _, _, _, info = env.step(action)
            q1, v1 = env.get_state()
            # info["x_velocity"] is the finite difference of qpos[0] over the step
            assert info["x_velocity"] == pytest.approx((q1[0] - x_before) / dt)
            expected = step_cost(task, CostSpec("velocity"), qpos=q1, qvel=v1, action=action,
                                 x_velocity=info["x_velocity"])
            assert info["cost"] == expected == want
    finally:
        env.close()


@pytest.mark.parametrize("task", TASK_NAMES)
def test_reward_and_obs_unchanged(task):
    qpos, qvel, action = (np.array(x, dtype=np.float64) for x in HAND_STATES[task])
    plain = gymnasium.make(TASKS[task].gym_id)
    wrapped = make_env(task)
    try:
        plain.reset(seed=0)
        wrapped.reset(seed=0)
        plain.unwrapped.set_state(qpos, qvel)
        wrapped.set_state(qpos, qvel)
        o1, r1, t1, tr1, i1 = plain.step(action)
        o2, r2, t2, tr2, i2 = wrapped.step(action)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and t1 == t2 and tr1 == tr2
        assert set(i2) == set(i1) | {"cost"}
    finally:
        plain.close()
        wrapped.close()


def test_make_env_options_and_set_state_validation():
    env = make_env("Hopper", max_episode_steps=3, terminate_when_unhealthy=False)
    try:
        assert env.spec.max_episode_steps == 3
        env.reset(seed=0)
        truncs = [env.step(np.zeros(3))[3] for _ in range(3)]
        assert truncs == [False, False, True]
        with pytest.raises(ValueError, match="qvel for Hopper must be .* length 6"):
            env.set_state(np.zeros(6), np.zeros(5))
    finally:
        env.close()

"""Tests of the pure, batched ProDMP (sb3_diskill_envs.mp.prodmp), including parity with mp_pytorch 0.1.4."""

from __future__ import annotations

import dataclasses
import logging

import pytest
import torch

from sb3_diskill_envs.mp.prodmp import PRECOMPUTE_HORIZON, ProDMPConfig, prodmp_trajectory
from sb3_diskill_envs.tasks.box_pushing import box_pushing_mp_config
from sb3_diskill_envs.tasks.mini_golf import mini_golf_mp_config
from sb3_diskill_envs.tasks.reacher import reacher_mp_config
from sb3_diskill_envs.tasks.table_tennis import table_tennis_mp_config

F64 = torch.float64

# The tasks' ProDMPs (the package's own configs), with a longer duration where a test wants more of the movement,
# and mini golf's reduced to 2 joints with a basis function outside the grid and unit scales (num_basis_outside > 0).
REACHER = dataclasses.replace(reacher_mp_config(), duration=4.0)
TABLE_TENNIS = dataclasses.replace(table_tennis_mp_config(), duration=2.8)
BOX_PUSHING = dataclasses.replace(box_pushing_mp_config(), duration=2.0)
MINI_GOLF = dataclasses.replace(
    mini_golf_mp_config(), num_dof=2, duration=2.0, num_basis=6, num_basis_outside=1, weights_scale=1.0, goal_scale=1.0
)

# (config, times) of each task
TASKS = {
    "reacher": (REACHER, 0.02 * torch.arange(200, dtype=F64)),
    "table_tennis": (TABLE_TENNIS, 0.008 * torch.arange(351, dtype=F64)),
    "box_pushing": (BOX_PUSHING, 0.02 * torch.arange(101, dtype=F64)),
    "mini_golf": (MINI_GOLF, 0.02 * torch.arange(101, dtype=F64)),
}


def random_inputs(
    config: ProDMPConfig, batch: tuple[int, ...], dtype: torch.dtype = F64, seed: int = 0, zero_vel: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random params (tau/delay drawn inside their bounds), init_pos and init_vel."""
    gen = torch.Generator().manual_seed(seed)
    params = torch.randn(*batch, config.num_params, generator=gen, dtype=F64)
    layout = config.param_layout()
    if config.learn_tau:
        low, high = config.tau_bound
        params[..., layout.tau_index] = low + (high - low) * torch.rand(batch, generator=gen, dtype=F64)
    if config.learn_delay:
        low, high = config.delay_bound
        params[..., layout.delay_index] = low + (high - low) * torch.rand(batch, generator=gen, dtype=F64)
    init_pos = torch.randn(*batch, config.num_dof, generator=gen, dtype=F64)
    init_vel = torch.randn(*batch, config.num_dof, generator=gen, dtype=F64)
    if zero_vel:
        init_vel.zero_()
    return params.to(dtype), init_pos.to(dtype), init_vel.to(dtype)


# ---------------------------------------------------------------------------------------------------------------------
# Config / layout
# ---------------------------------------------------------------------------------------------------------------------


def test_num_params_and_layout() -> None:
    assert REACHER.num_params == 5 * 6
    assert TABLE_TENNIS.num_params == 2 + 7 * 3
    assert MINI_GOLF.num_params == 1 + 2 * 6
    layout = TABLE_TENNIS.param_layout()
    assert (layout.tau_index, layout.delay_index, layout.mp_offset) == (0, 1, 2)
    assert layout.goal_indices is None
    assert layout.weight_indices[1] == (5, 6, 7)
    layout = BOX_PUSHING.param_layout()
    assert layout.tau_index is None and layout.delay_index is None
    assert layout.weight_indices[0] == (0, 1, 2, 3) and layout.goal_indices[:2] == (4, 9)
    # Bounds given as lists are normalised, so the config stays hashable.
    config = dataclasses.replace(MINI_GOLF, tau_bound=[0.45, 1.7])
    assert config.tau_bound == (0.45, 1.7)
    hash(config)


# ---------------------------------------------------------------------------------------------------------------------
# Dynamics properties
# ---------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("task", list(TASKS))
def test_initial_conditions_hold(task: str, dtype: torch.dtype) -> None:
    config, grid = TASKS[task]
    batch = 6
    params, init_pos, init_vel = random_inputs(config, (batch,), dtype, seed=1)
    # Initial times: per sample, after the largest possible delay (so a non-zero init_vel is allowed).
    start = max(config.delay, config.delay_bound[1] if config.learn_delay else 0.0)
    init_time = start + 0.3 * torch.rand(batch, generator=torch.Generator().manual_seed(2), dtype=F64)
    times = torch.cat([grid, init_time]).to(dtype)  # the last `batch` times are the initial times
    pos, vel = prodmp_trajectory(config, params, init_pos, init_vel, times, init_time.to(dtype))
    assert pos.shape == vel.shape == (batch, times.shape[0], config.num_dof)
    assert pos.dtype == vel.dtype == dtype
    idx = torch.arange(batch)
    at_init = grid.shape[0] + idx
    tol = dict(atol=1e-10, rtol=1e-10) if dtype == F64 else dict(atol=2e-5, rtol=2e-5)
    torch.testing.assert_close(pos[idx, at_init], init_pos, **tol)
    torch.testing.assert_close(vel[idx, at_init], init_vel, **tol)


def test_before_delay_holds_initial_state() -> None:
    config, times = TASKS["table_tennis"]
    params, init_pos, init_vel = random_inputs(config, (5,), zero_vel=True)
    pos, vel = prodmp_trajectory(config, params, init_pos, init_vel, times)
    delay = params[:, 1]
    waiting = times[None, :] <= delay[:, None]  # (B, T)
    assert waiting.any() and (~waiting).any()
    torch.testing.assert_close(pos[waiting], init_pos[:, None, :].expand_as(pos)[waiting], atol=1e-12, rtol=0)
    assert vel[waiting].abs().max() < 1e-12
    assert (pos[~waiting] - init_pos[:, None, :].expand_as(pos)[~waiting]).abs().max() > 1e-3


@pytest.mark.parametrize("relative_goal", [False, True])
def test_converges_to_goal(relative_goal: bool) -> None:
    config = ProDMPConfig(
        num_dof=3, duration=1.0, num_basis=6, alpha=25.0, alpha_phase=3.0, relative_goal=relative_goal, goal_scale=0.5
    )
    params, init_pos, init_vel = random_inputs(config, (4,), seed=3)
    times = torch.linspace(0.0, PRECOMPUTE_HORIZON * config.duration, 601, dtype=F64)
    pos, vel = prodmp_trajectory(config, params, init_pos, init_vel, times)
    goal = config.goal_scale * params.reshape(4, 3, -1)[..., -1] + (init_pos if relative_goal else 0.0)
    torch.testing.assert_close(pos[:, -1], goal, atol=1e-6, rtol=0)
    assert vel[:, -1].abs().max() < 1e-5
    # ... and it is a real movement, not a constant.
    assert (pos[:, 0] - goal).abs().max() > 0.1


def test_batched_equals_one_by_one_with_broadcasting() -> None:
    config, times = TASKS["table_tennis"]
    params, _, _ = random_inputs(config, (2, 3), seed=4)
    _, init_pos, init_vel = random_inputs(config, (3,), seed=5, zero_vel=True)  # broadcast over the first dim
    pos, vel = prodmp_trajectory(config, params, init_pos, init_vel, times)
    assert pos.shape == (2, 3, times.shape[0], config.num_dof)
    for i in range(2):
        for j in range(3):
            pos_ij, vel_ij = prodmp_trajectory(config, params[i, j], init_pos[j], init_vel[j], times)
            assert pos_ij.shape == (times.shape[0], config.num_dof)
            torch.testing.assert_close(pos[i, j], pos_ij, atol=1e-12, rtol=1e-12)
            torch.testing.assert_close(vel[i, j], vel_ij, atol=1e-12, rtol=1e-12)


def test_result_independent_of_call_history() -> None:
    config, times = TASKS["reacher"]
    params, init_pos, init_vel = random_inputs(config, (3,), seed=6)
    fresh = dataclasses.replace(config, alpha=11.0)  # never used before: its basis is first built in inference mode
    with torch.inference_mode():
        prodmp_trajectory(fresh, params, init_pos, init_vel, times)
    first = prodmp_trajectory(config, params, init_pos, init_vel, times)
    prodmp_trajectory(BOX_PUSHING, *random_inputs(BOX_PUSHING, (2,)), times[:50])
    prodmp_trajectory(config, params.float(), init_pos.float(), init_vel.float(), times.float())
    second = prodmp_trajectory(config, params, init_pos, init_vel, times)
    torch.testing.assert_close(first, second, atol=0, rtol=0)
    # The basis cached under inference mode is still usable with autograd.
    p = params.clone().requires_grad_(True)
    prodmp_trajectory(fresh, p, init_pos, init_vel, times)[0].sum().backward()
    assert p.grad is not None and p.grad.abs().sum() > 0


# ---------------------------------------------------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------------------------------------------------


def _loss(config, params, init_pos, init_vel, times, weights_pos, weights_vel) -> torch.Tensor:
    pos, vel = prodmp_trajectory(config, params, init_pos, init_vel, times)
    return (pos * weights_pos).sum() + (vel * weights_vel).sum()


@pytest.mark.parametrize("task", ["table_tennis", "box_pushing"])
def test_gradients_reach_parameters(task: str) -> None:
    config, times = TASKS[task]
    params, init_pos, init_vel = random_inputs(config, (2,), seed=7, zero_vel=config.learn_delay)
    gen = torch.Generator().manual_seed(8)
    weights_pos = torch.randn(2, times.shape[0], config.num_dof, generator=gen, dtype=F64)
    weights_vel = torch.randn(2, times.shape[0], config.num_dof, generator=gen, dtype=F64)
    params = params.requires_grad_(True)
    init_pos = init_pos.requires_grad_(True)
    init_vel = init_vel.requires_grad_(True)
    _loss(config, params, init_pos, init_vel, times, weights_pos, weights_vel).backward()
    for tensor in (params, init_pos, init_vel):
        assert tensor.grad is not None and torch.isfinite(tensor.grad).all()
    assert (params.grad != 0).all(), "every parameter (incl. tau/delay) must influence the trajectory"
    assert init_pos.grad.abs().sum() > 0 and init_vel.grad.abs().sum() > 0

    # Central finite differences (float64) on a weight, the last parameter and, when learned, tau and delay.
    layout = config.param_layout()
    entries = [layout.weight_indices[0][1], config.num_params - 1]
    entries += [i for i in (layout.tau_index, layout.delay_index) if i is not None]
    eps = 1e-6
    with torch.no_grad():
        for k in entries:
            bump = torch.zeros_like(params)
            bump[1, k] = eps
            plus = _loss(config, params + bump, init_pos, init_vel, times, weights_pos, weights_vel)
            minus = _loss(config, params - bump, init_pos, init_vel, times, weights_pos, weights_vel)
            numeric = ((plus - minus) / (2 * eps)).item()
            analytic = params.grad[1, k].item()
            assert analytic == pytest.approx(numeric, rel=1e-5, abs=1e-6), f"param index {k}"


# ---------------------------------------------------------------------------------------------------------------------
# Parity with the authors' implementation (mp_pytorch 0.1.4, GPL, test-only)
# ---------------------------------------------------------------------------------------------------------------------


#: the fields of a ProDMPConfig that mp_pytorch's ProDMP takes, under the same names, in ``mp_args``
MP_PYTORCH_ARGS = (
    "num_basis basis_bandwidth_factor num_basis_outside alpha alpha_phase dt weights_scale goal_scale"
    " auto_scale_basis relative_goal disable_goal"
).split()
#: the other keywords of mp_pytorch's ``MPFactory.init_mp`` -> the ProDMPConfig field each takes
MP_PYTORCH_KWARGS = dict(
    num_dof="num_dof", tau="duration", delay="delay", learn_tau="learn_tau", learn_delay="learn_delay"
)


def mp_pytorch_reference(
    config: ProDMPConfig,
    params: torch.Tensor,
    init_pos: torch.Tensor,
    init_vel: torch.Tensor,
    times: torch.Tensor,
    init_time: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Trajectories of a batch (B, P) computed by mp_pytorch's ProDMP via MPFactory / update_inputs / get_trajs."""
    pytest.importorskip("mp_pytorch")
    from mp_pytorch.mp import MPFactory

    root_logger = logging.getLogger()
    old_level = root_logger.level
    root_logger.setLevel(logging.ERROR)  # mp_pytorch warns about padding / goal scaling through `logging`
    try:
        mp = MPFactory.init_mp(
            mp_type="prodmp",
            mp_args={name: getattr(config, name) for name in MP_PYTORCH_ARGS},
            **{keyword: getattr(config, field) for keyword, field in MP_PYTORCH_KWARGS.items()},
            dtype=params.dtype,
        )
    finally:
        root_logger.setLevel(old_level)
    batch = params.shape[0]
    mp.update_inputs(
        times=times.expand(batch, -1),
        params=params,
        init_time=init_time.expand(batch),
        init_pos=init_pos,
        init_vel=init_vel,
    )
    trajs = mp.get_trajs(
        get_pos=True, get_pos_cov=False, get_pos_std=False, get_vel=True, get_vel_cov=False, get_vel_std=False
    )
    return trajs["pos"], trajs["vel"]


@pytest.mark.parametrize("task", list(TASKS))
def test_matches_mp_pytorch(task: str) -> None:
    pytest.importorskip("mp_pytorch")
    config, times = TASKS[task]
    params, init_pos, init_vel = random_inputs(config, (16,), seed=9, zero_vel=config.learn_delay)
    init_time = torch.zeros((), dtype=F64)
    ref_pos, ref_vel = mp_pytorch_reference(config, params, init_pos, init_vel, times, init_time)
    pos, vel = prodmp_trajectory(config, params, init_pos, init_vel, times, init_time)
    assert ref_pos.abs().max() > 0.5  # non-trivial trajectories
    torch.testing.assert_close(pos, ref_pos, atol=1e-6, rtol=0)
    torch.testing.assert_close(vel, ref_vel, atol=1e-6, rtol=0)


@pytest.mark.parametrize("num_basis, dt", [(1, 0.01), (2, 0.01), (3, 0.01), (4, 0.008), (5, 0.0035)])
def test_matches_mp_pytorch_fixed_delay_and_batched_init_time(num_basis: int, dt: float) -> None:
    """Also covers grids where duration / dt is not an integer (1.5 / 0.008 = 187.5, 1.5 / 0.0035 = 428.57...)."""
    pytest.importorskip("mp_pytorch")
    config = ProDMPConfig(
        num_dof=3, duration=1.5, num_basis=num_basis, delay=0.2, auto_scale_basis=True, relative_goal=True, dt=dt
    )
    times = 0.01 * torch.arange(400, dtype=F64)
    params, init_pos, init_vel = random_inputs(config, (8,), seed=10)
    init_time = 0.2 + torch.rand(8, generator=torch.Generator().manual_seed(11), dtype=F64)
    ref_pos, ref_vel = mp_pytorch_reference(config, params, init_pos, init_vel, times, init_time)
    pos, vel = prodmp_trajectory(config, params, init_pos, init_vel, times, init_time)
    # Times before init_time integrate the DMP backwards (values grow like exp(alpha * (s_b - s) / 2)): relative check.
    torch.testing.assert_close(pos, ref_pos, atol=1e-6, rtol=1e-9)
    torch.testing.assert_close(vel, ref_vel, atol=1e-6, rtol=1e-9)


# ---------------------------------------------------------------------------------------------------------------------
# Bad inputs
# ---------------------------------------------------------------------------------------------------------------------


def test_bad_inputs_raise_value_error_naming_the_argument() -> None:
    config, times = TASKS["table_tennis"]
    params, init_pos, init_vel = random_inputs(config, (2,), zero_vel=True)
    call = prodmp_trajectory

    with pytest.raises(ValueError, match=r"params must have shape \(\*B, P=23\)"):
        call(config, params[:, :-1], init_pos, init_vel, times)
    with pytest.raises(ValueError, match="params must be a floating-point"):
        call(config, params.long(), init_pos, init_vel, times)
    with pytest.raises(ValueError, match=r"init_pos must have shape \(\*B, D=7\)"):
        call(config, params, init_pos[:, :3], init_vel, times)
    with pytest.raises(ValueError, match=r"init_vel must have shape \(\*B, D=7\)"):
        call(config, params, init_pos, init_vel[:, :6], times)
    with pytest.raises(ValueError, match=r"times must have shape \(T,\)"):
        call(config, params, init_pos, init_vel, times[None].expand(2, -1))
    with pytest.raises(ValueError, match="batch shapes do not broadcast"):
        call(config, params, init_pos[:1].expand(3, -1), init_vel, times)
    for name in ("params", "init_pos", "init_vel", "times"):
        args = dict(params=params.clone(), init_pos=init_pos.clone(), init_vel=init_vel.clone(), times=times.clone())
        args[name].view(-1)[0] = float("nan") if name != "times" else float("inf")
        with pytest.raises(ValueError, match=f"{name} contains NaN or inf"):
            call(config, **args)
    bad = params.clone()
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match=r"params\[\.\.\., 0\] \(tau\) must lie within config.tau_bound"):
        call(config, bad, init_pos, init_vel, times)
    bad = params.clone()
    bad[1, 1] = 0.01
    with pytest.raises(ValueError, match=r"params\[\.\.\., 1\] \(delay\) must lie within config.delay_bound"):
        call(config, bad, init_pos, init_vel, times)
    with pytest.raises(ValueError, match="init_vel must be zero where init_time < delay"):
        call(config, params, init_pos, init_vel + 1.0, times)
    with pytest.raises(ValueError, match="times must satisfy"):
        call(REACHER, *random_inputs(REACHER, (2,)), torch.tensor([0.0, 6 * REACHER.duration + 0.1], dtype=F64))


@pytest.mark.parametrize(
    "changes, field",
    [
        (dict(num_dof=0), "num_dof"),
        (dict(num_basis=2.0), "num_basis"),
        (dict(num_basis_outside=2), "num_basis_outside"),
        (dict(duration=-1.0), "duration"),
        (dict(dt=float("nan")), "dt"),
        (dict(alpha=0.0), "alpha"),
        (dict(delay=-0.1), "delay"),
        (dict(learn_tau=True), "tau_bound"),
        (dict(learn_tau=True, tau_bound=(1.0, 0.5)), "tau_bound"),
        (dict(learn_tau=True, tau_bound=(0.0, 0.5)), "tau_bound"),
        (dict(learn_delay=True), "delay_bound"),
        (dict(learn_delay=True, delay_bound=(-0.1, 0.5)), "delay_bound"),
        (dict(relative_goal=1), "relative_goal"),
    ],
)
def test_bad_config_raises(changes: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"ProDMPConfig.{field}"):
        dataclasses.replace(BOX_PUSHING, **changes)

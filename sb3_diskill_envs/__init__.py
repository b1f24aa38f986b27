"""Di-SkilL's tasks as Gymnasium environments, registered under the ``diskill/`` namespace on import.

Black-box ids (``diskill/<Task>-v0``): observation = context, action = motion-primitive parameters,
one ``step`` = one whole episode; ``env.unwrapped.sample_contexts(n, rng)`` and
``env.unwrapped.execute(contexts, params)`` batch episodes; the MuJoCo ones replan with
``gym.make(id, replan=ReplanSchedule(every, max_plans))`` (:mod:`sb3_diskill_envs.mp.replanning`). Step-based
ids (``...Step-v0``) expose the same dynamics and return with torque actions, for step-based RL.
"""

from gymnasium.envs.registration import register, registry

__all__ = ["BLACK_BOX_IDS", "STEP_BASED_IDS"]

BLACK_BOX_IDS = {
    "diskill/Reacher5L-v0": "sb3_diskill_envs.tasks.reacher:Reacher5LEnv",
    "diskill/Reacher5LGoalSwitch-v0": "sb3_diskill_envs.tasks.reacher_goal_switch:Reacher5LGoalSwitchEnv",
    "diskill/MultimodalBandit-v0": "sb3_diskill_envs.tasks.bandit:MultimodalBanditEnv",
    "diskill/HopperJump-v0": "sb3_diskill_envs.tasks.hopper_jump:HopperJumpEnv",
    "diskill/BoxPushingObstacle-v0": "sb3_diskill_envs.tasks.box_pushing:BoxPushingObstacleEnv",
    "diskill/BoxPushingObstacleGoalSwitch-v0": (
        "sb3_diskill_envs.tasks.box_pushing_goal_switch:BoxPushingObstacleGoalSwitchEnv"
    ),
    "diskill/MiniGolf-v0": "sb3_diskill_envs.tasks.mini_golf:MiniGolfEnv",
    "diskill/TableTennis-v0": "sb3_diskill_envs.tasks.table_tennis:TableTennisEnv",
    "diskill/TableTennisHard-v0": "sb3_diskill_envs.tasks.table_tennis:TableTennisHardEnv",
}
STEP_BASED_IDS = {
    "diskill/Reacher5LStep-v0": ("sb3_diskill_envs.tasks.reacher:Reacher5LStepEnv", 200),
    "diskill/BoxPushingObstacleStep-v0": ("sb3_diskill_envs.tasks.box_pushing:BoxPushingObstacleStepEnv", 100),
}

for _env_id, _entry_point in BLACK_BOX_IDS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point)
for _env_id, (_entry_point, _steps) in STEP_BASED_IDS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry_point, max_episode_steps=_steps)

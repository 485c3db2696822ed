"""slackrl's own tasks, registered with gymnasium on import.

``VariableImpedance-v0`` (alias ``ImpedanceM``): the slack paper's variable-impedance robot study in MuJoCo
(:mod:`slackrl.tasks.impedance`); ``VariableImpedanceTarget-v0``, the same task whose action names target gains
rather than their change per step (its ``action_mode = "target"``).
"""

import gymnasium as gym

VARIABLE_IMPEDANCE = "VariableImpedance-v0"
VARIABLE_IMPEDANCE_TARGET = "VariableImpedanceTarget-v0"

if VARIABLE_IMPEDANCE not in gym.envs.registry:
    gym.register(VARIABLE_IMPEDANCE, entry_point="slackrl.tasks.impedance:VariableImpedanceEnv", max_episode_steps=1000)
if VARIABLE_IMPEDANCE_TARGET not in gym.envs.registry:
    gym.register(VARIABLE_IMPEDANCE_TARGET, entry_point="slackrl.tasks.impedance:VariableImpedanceEnv",
                 max_episode_steps=1000, kwargs={"action_mode": "target"})

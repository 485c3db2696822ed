"""slackrl's own tasks, registered with gymnasium on import.

``VariableImpedance-v0`` (alias ``ImpedanceM``): the slack paper's variable-impedance robot study in MuJoCo
(:mod:`slackrl.tasks.impedance`); ``VariableImpedanceTarget-v0``, the same task whose action names target gains
rather than their change per step (its ``action_mode = "target"``); ``VariableImpedanceDampingOnly-v0`` and
``VariableImpedanceStiffnessOnly-v0``, the same task with k_p or k_d held at the best scripted constant's value (85
N/m, 2 N s/m) and the other gain left to learn.
"""

import gymnasium as gym

VARIABLE_IMPEDANCE = "VariableImpedance-v0"
VARIABLE_IMPEDANCE_TARGET = "VariableImpedanceTarget-v0"
VARIABLE_IMPEDANCE_DAMPING_ONLY = "VariableImpedanceDampingOnly-v0"
VARIABLE_IMPEDANCE_STIFFNESS_ONLY = "VariableImpedanceStiffnessOnly-v0"
VARIANTS = {
    VARIABLE_IMPEDANCE: {},
    VARIABLE_IMPEDANCE_TARGET: {"action_mode": "target"},
    VARIABLE_IMPEDANCE_DAMPING_ONLY: {"hold_k_p": 85.0},
    VARIABLE_IMPEDANCE_STIFFNESS_ONLY: {"hold_k_d": 2.0},
}
"""Each registered variant of the variable-impedance task with its constructor arguments (the held values are
:data:`slackrl.tasks.schedules.BEST_CONSTANT`'s, which a test checks)."""

for task_id, kwargs in VARIANTS.items():
    if task_id not in gym.envs.registry:
        gym.register(task_id, entry_point="slackrl.tasks.impedance:VariableImpedanceEnv", max_episode_steps=1000,
                     kwargs=kwargs)

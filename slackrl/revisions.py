"""The current revision of each task built into slackrl, as plain data (the report reads it without gymnasium).

A task's class takes its ``revision`` from here; a run stores the revision it trained at (``task_revision`` in its
config), so a report can mark runs of an older revision of the task.
"""

TASK_REVISIONS = {
    "VariableImpedance-v0": 2,
    "VariableImpedanceTarget-v0": 2,
    "VariableImpedanceDampingOnly-v0": 2,
    "VariableImpedanceStiffnessOnly-v0": 2,
}
"""VariableImpedance-v0: 2, the impedance loop reads joint angles and velocities through sensor noise (the chatter
torque); 1, positions observed relative to p_ini in threshold units; 0, the first release's (positions in metres).
VariableImpedanceTarget-v0 is the same class with target gains as its action (``action_mode = "target"``): its
revision is VariableImpedance-v0's, and so is that of VariableImpedanceDampingOnly-v0 and
VariableImpedanceStiffnessOnly-v0 (the same class with one gain held)."""

"""The filter, no I/O: one file per step of the method.

state.py      the joint state x, P (the only code indexing them) and the features' life cycle
motion.py     predict's inputs: odometry interpolation, accumulated motion, Q, ICP motion
associate.py  compatibility, χ² and extent gates, nearest neighbour, JCBB, known association
update.py     pairs → one batched update
map.py        augmentation, tentative lines (min_observations), deletion, line extents
step.py       Slam: records in; one step predict → associate → update → map
telemetry.py  step outputs, map snapshots, history, Result, NEES, scoring against truth
"""

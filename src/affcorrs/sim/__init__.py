"""The paper's robot experiment in simulation (``affcorrs sim``): PyBullet scenes of procedurally
built objects with labelled parts, a Franka Panda executing the grasp and contain skills, the
paper's success rule, reports.  PyBullet is imported only inside the functions that need it.

Modules: :mod:`.objects` (objects with one link per part), :mod:`.worlds` (seeded scenes, the
world), :mod:`.camera` (RGB, metric depth, segmentation; the matching skills camera),
:mod:`.robot` (Panda IK and control), :mod:`.trials` (perception methods, executors, success
rule), :mod:`.report` (records, pictures, summary, table), :mod:`.cli`.
"""

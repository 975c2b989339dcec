"""The recipes that more than one command runs, once: the artifact of a policy (``compile``), the
int8 calibration and its report (``int8``), the reachability verdicts over a task's training
domain (``reachability``) and a checkpoint's deterministic returns (``evaluate``). Between the
layers they combine (learn, sim, backends, targets, formats, analysis) and the commands, which turn
options into one call here and a report (ARCHITECTURE.md)."""

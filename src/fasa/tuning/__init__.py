"""Tuning a policy's step schedule: the sequential paired procedure (``sequential``) and the schedule
file every entry point reads (``schedule``). Both are torch-free; `fasa tune` (fasa.eval.tune) runs
the procedure on the simulator through the same machinery as `fasa eval`."""

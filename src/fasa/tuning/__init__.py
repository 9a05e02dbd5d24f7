"""Tuning a policy's step schedule: the sequential paired procedure (``sequential``, with its statistics in
``betting`` and its error budget in ``alpha_split``), torch-free; `fasa tune` (fasa.eval.tune) runs it on the
simulator through the same machinery as `fasa eval`. The schedule file it writes, which every entry point reads, is
:mod:`fasa.schedule_file`."""

"""The lab: what keeps this repository's committed results current, not installed with the package.

Each module runs from the checkout's root as ``python -m lab.NAME`` (or through ``make regen``): the tuned tables
(:mod:`lab.tuned`), the tuner's checks (its simulation on problems with a known answer, :mod:`lab.simulate`; the
committed sweeps replayed through it, :mod:`lab.replay`; calibrate against the simulator, :mod:`lab.calibration_check`)
and their README blocks (:mod:`lab.tune_checks`). The package never imports it: deleting this folder leaves every
`fasa` command working.
"""

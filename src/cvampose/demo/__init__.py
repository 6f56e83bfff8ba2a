"""The demo and its experiments: :mod:`.demo` (``cvampose demo``: stages, settings, ``summary.json``), the ladder
of sizes (:mod:`.sizes`), the machine's calibration (:mod:`.calibration`), the time model that predicts each
size's minutes from it (:mod:`.time_model`, its fitted constants in ``time_model.json``), the stage runner
(:mod:`.pipeline`) and the paper's ablations (:mod:`.ablate`). Import the submodules; this package imports
nothing heavy."""

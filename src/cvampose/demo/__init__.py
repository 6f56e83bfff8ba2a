"""The demo and its experiments: :mod:`.demo` (``cvampose demo``: stages, settings, ``summary.json``), the ladder
of sizes (:mod:`.sizes`), the stage runner (:mod:`.pipeline`) and the paper's ablations (:mod:`.ablate`). Import
the submodules; this package imports nothing heavy."""

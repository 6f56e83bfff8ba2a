"""A trained run on disk: :mod:`.folder` (``Run``: the run folder, opened and checked in one place) and
:mod:`.checkpoint` (its safetensors + JSON files). Import the submodules; this package imports nothing heavy."""

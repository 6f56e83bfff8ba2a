"""Training: one loop (``fit``) for the CVAE and the heads, latents, DDP; the run folder they write and its
checkpoint files are :mod:`cvampose.run`.

Import from the submodules (``cvampose.train.cvae.train_cvae``, ``cvampose.train.heads.train_heads``; a run's
networks: ``cvampose.run.folder.Run.load_cvae`` / ``load_heads``); this package stays import-cheap.
"""

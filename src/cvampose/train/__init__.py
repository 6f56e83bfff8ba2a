"""Training: one loop (``fit``) for the CVAE and the heads, checkpoints (safetensors + JSON), latents, DDP.

Import from the submodules (``cvampose.train.cvae.train_cvae``, ``cvampose.train.heads.train_heads``,
``cvampose.run.checkpoint.load_cvae`` / ``load_heads``); this package stays import-cheap.
"""

"""Training: the settings (:mod:`.config`), the loop and validation (:mod:`.loop`), checkpoints
and exact resume (:mod:`.state`) and DDP (:mod:`.distributed`). ``fourdrvo train`` is
``fourdrvo.cli.train``."""

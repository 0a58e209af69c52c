"""Learning: demonstration loading and sequence sampling, the normaliser, training (AdamW,
cosine schedule with warm-up, EMA, validation, DDP), checkpoints and ``vista-rt train``.

Submodules are imported where they are used (torch is heavy); nothing is imported here."""

"""The one training loop (:mod:`~visuomotor.training.loop`) and checkpoints without pickle
(:mod:`~visuomotor.training.checkpoint`)."""

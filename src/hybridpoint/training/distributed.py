"""The former name of the training launcher: ``python -m hybridpoint.training.distributed`` runs
:func:`hybridpoint.training.launch.main` (the process-group helpers are in :mod:`hybridpoint.utils.distributed`)."""

from __future__ import annotations

from .launch import DATASETS, main

__all__ = ["DATASETS", "main"]

if __name__ == "__main__":
    main()

"""Generic CoCo: everything that runs from a :class:`coco_core.systems.System` alone.

:mod:`.micp` (SCIP ground truth), :mod:`.pinned` (the Clarabel problem with y pinned, built
once), :mod:`.strategies` (strategy keys and the dictionary), :mod:`.dataset` (parquet shards
and a manifest), :mod:`.predictors` (global classifier, per-group classifier, regression,
KNN, value-ranked strategies, a constant baseline), :mod:`.online` (the online solver),
:mod:`.evaluate` (the evaluation table).
"""

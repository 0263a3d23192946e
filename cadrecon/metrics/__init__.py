"""Metrics of the DeepCAD protocol as torchmetrics ``Metric``s (correct under DDP by construction).

* :mod:`cadrecon.metrics.accuracy`: ``CommandAccuracy`` (ACC_cmd), ``ParameterAccuracy``
  (ACC_param), ``CommandBreakdown`` (DeepCAD's per-command / per-argument tables),
  ``PrimitiveAccuracy`` (Line, Arc, Circle, Ext-Plane, Ext-Trans, Ext-Extent);
* :mod:`cadrecon.metrics.geometry`: ``ChamferDistance`` (mean, 10%-trimmed mean, median) and
  ``InvalidRate``;
* :mod:`cadrecon.metrics.reconstruction`: ``score_reconstructions``, per-shape Chamfer distance
  of predicted vectors built in the kernel's worker pool.

Nothing is imported here, so importing the package costs nothing (torchmetrics is slow to import).
"""

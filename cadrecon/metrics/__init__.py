"""Metrics of the DeepCAD and cadrille protocols as torchmetrics ``Metric``s (correct under DDP by construction).

* :mod:`cadrecon.metrics.accuracy`: ``CommandAccuracy`` (ACC_cmd), ``ParameterAccuracy``
  (ACC_param), ``ParameterCoverage`` (its share of shapes), ``CommandBreakdown`` (DeepCAD's
  per-command / per-argument tables),
  ``PrimitiveAccuracy`` (Line, Arc, Circle, Ext-Plane, Ext-Trans, Ext-Extent);
* :mod:`cadrecon.metrics.geometry`: ``ChamferDistance`` (mean, 10%-trimmed mean, median),
  ``InvalidRate`` and ``VolumetricIoU``;
* :mod:`cadrecon.metrics.reconstruction`: ``score_reconstructions``, per-shape Chamfer distance
  of predicted vectors built in the kernel's worker pool (DeepCAD's protocol);
* :mod:`cadrecon.metrics.cadrille`: ``score_cadrille``, per-shape IoU and unit-cube Chamfer
  distance (the cadrille protocol);
* :mod:`cadrecon.metrics.suite`: ``ProgramMetrics``, the ``MetricCollection`` of an evaluation
  stage, which metric fills which key;
* :mod:`cadrecon.metrics.keys`: every reported key declared once, with its label and unit.

Nothing is imported here, so importing the package costs nothing (torchmetrics is slow to import).
"""

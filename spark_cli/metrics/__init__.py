"""The paper's evaluation metrics (docs/metrics.md), the same code for every method.

extrinsics.py  rotation / translation error vs gt and frame-to-frame stability (Tables I, II)
geom.py        E_geom, multi-view geometric consistency (Eq. 17)
temporal.py    E_temp, temporal stability (Eq. 18)
surface.py     accuracy / completeness / outlier rate vs the gt mesh
fps.py         frame-rate timing and machine description (Tables VI, VII)
evaluate.py    `spark eval`: runs or reads the methods, computes everything
report.py      report.json, report.md, PNG plots, console table
"""

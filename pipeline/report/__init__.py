"""``lato report``: a dataset folder as one self-contained HTML page (``build_report``).

``data`` reads and counts (numpy, pyarrow), ``render`` draws meshes and voxels headless (numba),
``figures`` makes the PNGs (matplotlib, Agg), ``page`` the HTML, ``build`` puts them together,
``browser`` opens a page in headless Chromium (selenium) to check it. Reads the dataset through
``pipeline.format`` and ``pipeline.eval`` only; no dask.
"""

from pipeline.report.build import ReportOptions, build_report

__all__ = ["ReportOptions", "build_report"]

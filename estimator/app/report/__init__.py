"""What a therapist reads: a session's clinical measures, its report page, progress over sessions.

- :func:`assess` fuses a session with one mode, measures its repetitions
  (:mod:`estimator.analysis.measures`) and, for the filter modes (``ekf``, ``ukf``, ``rts``, and ``batch``
  through the smoother it starts from), puts a confidence interval on every measure from draws of
  the RTS smoother's posterior (:func:`estimator.modes.filters.posterior_samples`).
- :func:`report_html` writes one self-contained page (it opens with no network): the arm in 3D,
  playable over time with the wrist's 2σ sphere; the elbow and wrist traces (x, y, z against time,
  ±2σ, the truth when the session has it); the wrist speed with the repetitions shaded; the measures
  per repetition with their intervals and the session's mean, sd and trend; data-quality notes. The
  interactive figures use plotly (the optional extra ``armtrack[report]``); without it, or with
  ``interactive=False``, the same page holds static PNG figures instead.
- :func:`progress_html` draws each measure's session mean (with its 95 % interval over the
  repetitions) against the session dates, with a least-squares trend per week.

Positions in the shoulder frame S (x forward, y to the subject's left, z up).
"""

from estimator.app.report.assessment import PROGRESS_MEASURES as PROGRESS_MEASURES
from estimator.app.report.assessment import Assessment as Assessment
from estimator.app.report.assessment import assess as assess
from estimator.app.report.assessment import have_plotly as have_plotly
from estimator.app.report.assessment import measures_json as measures_json
from estimator.app.report.assessment import measures_table as measures_table
from estimator.app.report.assessment import progress_rows as progress_rows
from estimator.app.report.assessment import progress_trends as progress_trends
from estimator.app.report.assessment import quality_notes as quality_notes
from estimator.app.report.assessment import session_date as session_date
from estimator.app.report.pages import progress_html as progress_html
from estimator.app.report.pages import report_html as report_html

__all__ = [
    "Assessment",
    "assess",
    "measures_table",
    "report_html",
    "progress_html",
    "session_date",
    "have_plotly",
    "quality_notes",
    "measures_json",
    "progress_rows",
    "progress_trends",
    "PROGRESS_MEASURES",
]

"""The paper's §5.1 simulation study and studies described in a file: trials, the paper's own figures, the
noise-scale trials, the results journal and tables.
"""

from calibration.study.paper import NOISE_VARIANCES, PARAMETER_SETS
from calibration.study.runner import StudyResult, run_study
from calibration.study.study_file import TABLE_FORMATS, Journal, load_study_file, study_hash, write_table
from calibration.study.trials import POSE_SETS, progress_bar

__all__ = [
    "NOISE_VARIANCES",
    "PARAMETER_SETS",
    "POSE_SETS",
    "TABLE_FORMATS",
    "Journal",
    "StudyResult",
    "load_study_file",
    "progress_bar",
    "run_study",
    "study_hash",
    "write_table",
]

"""The run directory: what ``gaft test``, ``gaft loso`` and ``gaft supervised`` write and ``gaft report`` reads.

``RUN/results.csv`` holds one row per (repetition, direction) with :data:`RESULT_COLUMNS`;
``RUN/summary.json`` the means, SDs, counts and references of the run.
"""

RESULTS_FILE = "results.csv"
SUMMARY_FILE = "summary.json"
RESULT_COLUMNS = (
    "repetition",
    "direction",
    "heldout_scenario",
    "split_id",
    "threshold",
    "tp",
    "fp",
    "fn",
    "tn",
    "f2",
    "recall",
    "precision",
    "inner_cv_f2",
    "outer_train_f2",
    "predicted_positive_rate",
    "zero_recall",
)

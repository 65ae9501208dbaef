"""The workflow every front end calls: whole tables through any registered model
(``session``: ``estimate_samples``, ``correct_samples``), the public API behind ``labcore``
(``api``), the calibrated stage-1 table (``calibrated_baseline``) and the guided session's
folder (``session_store``).
"""

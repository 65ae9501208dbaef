"""The core: what every layer above stands on, with no FEM, no Rerun and no front end.

Cavity geometry and its families (``geometry``, ``cavities``, ``cavity_syntax``), the
reference cubes, locations and grippers, measurement tables (``data``), the weighing, the
error metrics, the file formats the tool reads (``calibration_file``, ``surrogate_file``),
the robust fit both models share (``robust_fit``), tie rules, errors, and durable output.
"""

"""The method's three stages on one sample, for both models, above the core and below the FEM.

Stage 1 ``selection``; the influence model's stage 2 (``estimation``) and stage 3
(``correction``, against the ``Simulator`` protocol); the physics model's measurement model,
surrogate table, estimator (``physics_estimation``), correction, test of fit
(``unexplained``) and sequential design (``next_grasp``). None of them imports ``sim``: the
FEM reaches them through small interfaces that the layers above wire in.
"""

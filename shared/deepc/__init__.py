"""SVD-DeePC: Hankel data model, SVD reduction, the regularised QP of eq. (7) and its solvers."""

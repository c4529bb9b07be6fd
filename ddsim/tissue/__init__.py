"""Soft tissue (Bickel et al. 2009, notes sec. 2.2 and ch. 4): linear tet FEM, per-element fits, strain-space RBF, nonlinear simulation."""

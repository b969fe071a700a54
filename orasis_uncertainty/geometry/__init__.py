"""Rigid motions: SO(3), SE(2), SE(3), single and batched, and the argument checks they share.

Conventions (all modules): poses map child to parent coordinates; tangents are translation
first, ``(x, y, theta)`` on SE(2) and ``(x, y, z, rx, ry, rz)`` on SE(3); perturbations are
on the right, ``T (+) xi = T Exp(xi)``; angles in radians, lengths in the caller's unit.

Two levels:

- The classes ``SE2``, ``SE3``, ``SE2Batch``, ``SE3Batch`` validate what users hand them and
  raise ``ValueError`` subclasses naming the argument.
- The kernels: the module-level functions of :mod:`.so3`, :mod:`.se2` (written in
  :mod:`.se2_arrays`) and :mod:`.se3` on raw arrays (any leading batch shape), without
  validation. They are the one implementation of the group arithmetic that the other layers
  call:

  - SE(2) on ``(..., 3)`` arrays ``[x, y, theta]``: ``se2.compose``, ``inverse``,
    ``between``, ``exp``, ``log``, ``adjoint``, ``inverse_adjoint``, ``right_jacobian`` /
    ``left_jacobian`` and their inverses, ``to_matrix`` / ``from_matrix``; scalar
    coefficients ``se2.jacobian_coeffs_float(w)`` (``sin w/w, (1-cos w)/w, (1-cos w)/w^2,
    (w-sin w)/w^2``) and their array form ``se2.jacobian_coeffs``.
  - SE(3) on pairs ``(R (..., 3, 3), t (..., 3))``: ``se3.compose``, ``inverse``,
    ``between``, ``exp``, ``log``, ``adjoint``, ``inverse_adjoint``, the Jacobians, and
    ``se3.q_coeffs`` (Barfoot-Furgale's Q coefficients).
  - SO(3): ``so3.exp`` / ``log``, the Jacobians, quaternions, roll-pitch-yaw; the scalar
    coefficients ``so3.exp_coeffs_float(t2)`` / ``so3.log_coeff_float(t2)`` and their array
    forms ``so3.exp_coeffs`` / ``so3.log_coeff``, the series ``so3.series_a`` ... ``series_d``,
    ``so3.exp_rows`` and ``so3.log_one`` for one rotation in scalar code.

  Costs: the array kernels are a fixed number of numpy passes over the batch (no Python loop);
  the ``*_float`` kernels are scalar Python for one element (the per-message paths).
- ``SE2.unchecked`` / ``SE3.unchecked`` (and the batches') build a pose from trusted parts
  without validation: for results of the kernels only.
"""

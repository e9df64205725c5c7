"""The needle model: rotations, kinematics (``move``, ``get_triplet``, eq. 1, duty cycling), the
exact executed ``Motion``, the ``Path`` of poses by arc length, the CasADi arc model shared by the
smoother and the MPC, and closed-form reachability."""

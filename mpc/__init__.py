"""Needle path-following controllers: the look-ahead P-controller (Alg. 2) and a receding-horizon MPC."""

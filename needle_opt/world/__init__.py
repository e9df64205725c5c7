"""The world: anatomy and whether the needle touches it.

``shapes/`` (every obstacle kind), ``scene`` (:class:`~needle_opt.world.scene.Scene`, TOML I/O,
digest), ``collision`` (swept-needle checks on arcs), ``judge`` (the certified clearance judge of
an executed motion), ``verify`` (independent verification of a plan), ``planted`` (random scenes
with a planted solution), ``plan_metrics``, and ``scenes/`` (the embedded DBS scene and the MNI
brain template).
"""

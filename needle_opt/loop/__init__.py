"""The closed loop: the true needle (``plant``), the imager (``sensor``), when to replan
(``replanning``), and :func:`~needle_opt.loop.simulate.simulate` with its ``SimConfig`` and
``Trial``. The loop never imports a planner, a controller or the app: they come in through the
protocols of :mod:`needle_opt.interfaces`."""

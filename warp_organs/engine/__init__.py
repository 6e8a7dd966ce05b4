"""The particle engine: particle state, neighbour grid, force and contact terms, solver.

:mod:`.state` holds :class:`ParticleState` and the particle flag bits; :mod:`.solver` the
neighbour grid, the terms and the :class:`Solver`.
"""

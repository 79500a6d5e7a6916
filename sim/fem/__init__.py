"""Hyperelastic, nearly incompressible hex8 finite elements (Warp kernels, Pardiso solves).

- :mod:`sim.fem.model`: :class:`FEModel` (mesh, material, stiffness scale, fibres) and
  :class:`FibreEntries`.
- :mod:`sim.fem.material`: NumPy reference laws (Mooney-Rivlin, Blemker fibres).
- :mod:`sim.fem.loads`: :class:`Loads` and the :class:`ForceTerm` protocol for extra forces.
- :mod:`sim.fem.static`: :func:`solve_static` -> :class:`StaticResult` (with tangent solves).
- :mod:`sim.fem.dynamics`: :func:`simulate`, a stream of :class:`DynamicState`.
- :mod:`sim.fem.assembly`: forces, tangents, fibre force per unit excitation.
"""

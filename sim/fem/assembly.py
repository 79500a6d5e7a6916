"""Mesh-derived data computed once per mesh, and evaluation of forces and tangents.

:class:`Discretization` holds the reference shape-function gradients, Gauss weights, the
lumped nodal volumes and the sparsity pattern of the (3N, 3N) stiffness matrix: the pattern
is built once per mesh, and each assembly only scatters element values into the CSR value
array by precomputed index (inside the Warp tangent kernel; no Python loop over elements).
DOF numbering: node n, component i -> 3n + i.

:class:`Evaluator` binds a model to a Warp device for one solve (it owns the device copies of
the model's arrays, so concurrent solves in threads share nothing mutable).
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import warp as wp

from sim.fem import kernels
from sim.hexmesh import GAUSS_POINTS, GAUSS_WEIGHTS, HexMesh, trilinear_gradients, trilinear_weights

if TYPE_CHECKING:
    from sim.fem.model import FEModel


class InvertedElementError(ValueError):
    """A configuration has an element with det F <= 0 at a Gauss point."""


class Discretization:
    """Everything about a mesh that the solver needs and that never changes with it.

    Attributes (NumPy, read-only by convention): ``grads`` (E, 8q, 8n, 3) reference gradients
    ∇X N; ``wdv`` (E, 8q) Gauss weight x det(dX/dr), m^3; ``rest_volume`` (E,) m^3;
    ``node_volume`` (N,) ∫ N_a dV, m^3 (lumped mass / density); ``indptr``, ``indices``: CSR
    pattern of the (3N, 3N) stiffness; ``base`` (E, 8, 8), ``stride`` (E, 8): scatter
    positions; ``free_dofs`` (3N,) bool.
    """

    def __init__(self, mesh: HexMesh) -> None:
        self.mesh = mesh
        nodes = np.asarray(mesh.nodes, dtype=float)
        hexes = np.asarray(mesh.hexes, dtype=np.int64)
        n = len(nodes)
        dN = trilinear_gradients(GAUSS_POINTS)  # (8q, 8n, 3) d/dr
        J0 = np.einsum("ena,qnb->eqab", nodes[hexes], dN)  # dX/dr
        det = np.linalg.det(J0)
        if np.any(det <= 0):
            bad = np.unique(np.nonzero(det <= 0)[0])[:10]
            raise InvertedElementError(f"hexes {bad.tolist()} are inverted in the rest state")
        self.grads = np.einsum("eqba,qnb->eqna", np.linalg.inv(J0), dN)
        self.wdv = det * GAUSS_WEIGHTS[None, :]
        self.rest_volume = self.wdv.sum(axis=1)
        Nq = trilinear_weights(GAUSS_POINTS)  # (8q, 8n)
        self.node_volume = np.bincount(
            hexes.ravel(), weights=np.einsum("eq,qn->en", self.wdv, Nq).ravel(), minlength=n
        )
        self._build_pattern(hexes, n)
        fixed = np.zeros(n, dtype=bool)
        fixed[np.asarray(mesh.fixed, dtype=np.int64)] = True
        self.free_dofs = np.repeat(~fixed, 3)
        rows = np.repeat(np.arange(3 * n), np.diff(self.indptr))
        self._bc_zero = ~(self.free_dofs[rows] & self.free_dofs[self.indices])
        self._bc_diag = np.flatnonzero(self._bc_zero & (rows == self.indices))
        self._device_arrays: dict[str, kernels.HexArrays] = {}
        self._laplacian: sp.csr_matrix | None = None  # built on first use
        self._lock = threading.Lock()

    def _build_pattern(self, hexes: np.ndarray, n: int) -> None:
        e = len(hexes)
        row = np.repeat(hexes[:, :, None], 8, axis=2)
        col = np.repeat(hexes[:, None, :], 8, axis=1)
        keys, inverse = np.unique(row * n + col, return_inverse=True)
        brow, bcol = keys // n, keys % n
        bptr = np.searchsorted(brow, np.arange(n + 1))
        deg = np.diff(bptr)
        blk = inverse.reshape(e, 8, 8)
        self.base = (9 * bptr[row] + 3 * (blk - bptr[row])).astype(np.int32)
        self.stride = (3 * deg[hexes]).astype(np.int32)
        i = np.arange(3)
        # position of (3 brow + i, 3 bcol + j) for every block
        pos = (
            9 * bptr[brow][:, None, None]
            + 3 * deg[brow][:, None, None] * i[None, :, None]
            + 3 * (np.arange(len(keys)) - bptr[brow])[:, None, None]
            + i[None, None, :]
        )
        self.nnz = 9 * len(keys)
        self.indices = np.empty(self.nnz, dtype=np.int32)
        self.indices[pos.ravel()] = np.broadcast_to(3 * bcol[:, None, None] + i, pos.shape).ravel()
        self.indptr = np.concatenate(
            [(9 * bptr[:-1, None] + 3 * deg[:, None] * i[None, :]).ravel(), [self.nnz]]
        ).astype(np.int32)

    @property
    def dof_count(self) -> int:
        return 3 * self.mesh.node_count

    def matrix(self, values: np.ndarray) -> sp.csr_matrix:
        """A (3N, 3N) CSR matrix on this pattern with the given values (nnz,)."""
        n = self.dof_count
        return sp.csr_matrix((values, self.indices, self.indptr), shape=(n, n), copy=False)

    def laplacian_matrix(self, weights: np.ndarray) -> sp.csr_matrix:
        """(3N, 3N) Σ_e w_e ∫_e ∇N_a·∇N_b dV ⊗ I₃ on this pattern (reference gradients), with
        zero rows and columns on fixed DOFs: the stiffness of a unit isotropic stress per
        element, scaled by ``weights`` (E,) Pa. It bounds the geometric stiffness of a stress
        of magnitude w_e (see :class:`sim.fem.static.NewtonShift`)."""
        w = np.asarray(weights, dtype=float)
        if w.shape != self.rest_volume.shape:
            raise ValueError(f"weights must be ({len(self.rest_volume)},), got {w.shape}")
        with self._lock:
            if self._laplacian is None:  # values = S w: S (nnz, E), fixed DOFs' rows empty
                e = len(self.wdv)
                lap = np.einsum("eq,eqai,eqbi->eab", self.wdv, self.grads, self.grads)
                i = np.arange(3)
                pos = self.base[:, :, :, None] + self.stride[:, :, None, None] * i + i
                rows = pos.reshape(e, 192)
                keep = ~self._bc_zero[rows]
                self._laplacian = sp.csr_matrix(
                    (
                        np.repeat(lap.reshape(e, 64), 3, axis=1)[keep],
                        (rows[keep], np.broadcast_to(np.arange(e)[:, None], rows.shape)[keep]),
                    ),
                    shape=(self.nnz, e),
                )
            S = self._laplacian
        return self.matrix(S @ w)

    def apply_dirichlet(self, values: np.ndarray) -> np.ndarray:
        """Values (nnz,) with the rows and columns of fixed DOFs replaced by identity ones."""
        out = values.copy()
        out[self._bc_zero] = 0.0
        out[self._bc_diag] = 1.0
        return out

    def hex_arrays(self, device: str) -> kernels.HexArrays:
        """The mesh arrays on a Warp device (uploaded once per device)."""
        with self._lock:
            h = self._device_arrays.get(device)
            if h is None:
                h = kernels.HexArrays()
                h.nodes = wp.array(self.mesh.hexes.astype(np.int32), dtype=wp.int32, device=device)
                h.grads = wp.array(self.grads, dtype=wp.vec3d, device=device)
                h.wdv = wp.array(self.wdv, dtype=wp.float64, device=device)
                h.vol0 = wp.array(self.rest_volume, dtype=wp.float64, device=device)
                h.base = wp.array(self.base, dtype=wp.int32, device=device)
                h.stride = wp.array(self.stride, dtype=wp.int32, device=device)
                self._device_arrays[device] = h
            return h


class Evaluator:
    """Internal forces, tangents and fibre sensitivities of one model on one Warp device.

    ``device``: a Warp device name; None means :func:`sim.fem.kernels.default_device`
    (``$GLOSSPLAN_DEVICE`` or ``"cpu"``). Positions are (N, 3) float m; forces N.
    """

    def __init__(self, model: FEModel, device: str | None = None) -> None:
        self.model = model
        self.device = kernels.ensure_device(device)
        disc = model.discretization
        self.disc = disc
        self.hex = disc.hex_arrays(self.device)
        self.params = kernels.material_params(model.material, model.blemker)
        fib = model.fibre_entries
        order = np.argsort(fib.element, kind="stable")
        self._fibre_order = order
        counts = np.bincount(fib.element, minlength=model.mesh.element_count)
        start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        dev = self.device
        self._fib_element = wp.array(fib.element.astype(np.int32), dtype=wp.int32, device=dev)
        self._fib_direction = wp.array(fib.direction.reshape(-1, 3), dtype=wp.vec3d, device=dev)
        self._fib_sigma = wp.array(fib.sigma_max, dtype=wp.float64, device=dev)
        d = kernels.ModelArrays()
        d.scale = wp.array(model.scale, dtype=wp.float64, device=dev)
        d.start = wp.array(start, dtype=wp.int32, device=dev)
        d.direction = wp.array(fib.direction[order].reshape(-1, 3), dtype=wp.vec3d, device=dev)
        d.sigma_max = wp.array(fib.sigma_max[order], dtype=wp.float64, device=dev)
        d.excitation = wp.array(fib.excitation[order], dtype=wp.float64, device=dev)
        d.u_scale = wp.float64(1.0)
        self._arrays = d
        self._excitation = fib.excitation

    def _model_arrays(self, excitation: np.ndarray | None, u_scale: float) -> kernels.ModelArrays:
        d = self._arrays
        if excitation is not None and not np.array_equal(excitation, self._excitation):
            exc = np.asarray(excitation, dtype=float)
            if exc.shape != self._excitation.shape:
                raise ValueError(
                    f"excitation must have one value per fibre entry "
                    f"({self._excitation.shape[0]}), got {exc.shape}"
                )
            d.excitation = wp.array(exc[self._fibre_order], dtype=wp.float64, device=self.device)
            self._excitation = exc.copy()
        d.u_scale = wp.float64(u_scale)
        return d

    def _positions(self, x: np.ndarray) -> wp.array:
        x = np.asarray(x, dtype=float)
        if x.shape != (self.model.mesh.node_count, 3):
            raise ValueError(f"positions must be ({self.model.mesh.node_count}, 3), got {x.shape}")
        return wp.array(x, dtype=wp.vec3d, device=self.device)

    def forces(
        self, x: np.ndarray, excitation: np.ndarray | None = None, u_scale: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Internal forces ∂Π/∂x (N, 3), element volume ratios θ (E,) and min det F (E,).

        ``excitation`` (M,) overrides the model's; ``u_scale`` multiplies it (continuation).
        Elements with min det F <= 0 contribute no force: check the third output.
        """
        d = self._model_arrays(excitation, u_scale)
        return kernels.launch_forces(self._positions(x), self.hex, self.params, d, self.device)

    def element_forces(self, x: np.ndarray) -> np.ndarray:
        """(E, 8, 3): each element's internal nodal forces at positions x (N, 3), before
        assembly; zero for an inverted element. An element's forces depend only on its own
        stiffness scale and fibres."""
        d = self._model_arrays(None, 1.0)
        return kernels.launch_element_forces(
            self._positions(x), self.hex, self.params, d, self.device
        )

    def tangent_values(
        self,
        x: np.ndarray,
        excitation: np.ndarray | None = None,
        u_scale: float = 1.0,
        pressure: np.ndarray | None = None,
    ) -> np.ndarray:
        """(nnz,) values of the tangent ∂²Π/∂x² on :attr:`Discretization.indices`.
        ``pressure`` (E,) Pa replaces sκ(θ-1) in the geometric volumetric term (mixed
        Newton; see :func:`sim.fem.kernels.launch_tangent`)."""
        d = self._model_arrays(excitation, u_scale)
        return kernels.launch_tangent(
            self._positions(x), self.hex, self.params, d, self.disc.nnz, self.device, pressure
        )

    def tangent(
        self, x: np.ndarray, excitation: np.ndarray | None = None, u_scale: float = 1.0
    ) -> sp.csr_matrix:
        """(3N, 3N) CSR tangent stiffness ∂²Π/∂x² (no boundary conditions applied)."""
        return self.disc.matrix(self.tangent_values(x, excitation, u_scale))

    def volume_rate(self, x: np.ndarray, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Element volume ratios θ (E,) at x and their derivatives along dx (N, 3): dθ·dx."""
        return kernels.launch_volume_rate(
            self._positions(x), self._positions(dx), self.hex, self.device
        )

    def fibre_force_per_excitation(self, x: np.ndarray) -> np.ndarray:
        """(M, 8, 3): force on the 8 nodes of its element that fibre entry k's active stress
        exerts per unit excitation at positions x (the active stress is linear in u), N.
        The assembled force is ``sum_k u_k out[k]`` at hexes[element[k]]."""
        return kernels.launch_fibre_unit_forces(
            self._positions(x),
            self.hex,
            self.params,
            self._fib_element,
            self._fib_direction,
            self._fib_sigma,
            self.device,
        )


def element_force_matrix(mesh, element: np.ndarray, per_entry: np.ndarray) -> sp.csc_matrix:
    """(3N, K) sparse matrix whose column k holds the nodal forces ``per_entry[k]`` ((K, 8,
    3)) at the DOFs of the nodes of element ``element[k]``."""
    k = len(element)
    nodes = np.asarray(mesh.hexes)[element]  # (K, 8)
    rows = (3 * nodes[:, :, None] + np.arange(3)).reshape(k, 24)
    cols = np.repeat(np.arange(k), 24)
    n = 3 * mesh.node_count
    return sp.csc_matrix((per_entry.reshape(-1), (rows.ravel(), cols)), shape=(n, k))


def fibre_force_matrix(model: FEModel, per_entry: np.ndarray) -> sp.csc_matrix:
    """(3N, M) sparse matrix whose column k is fibre entry k's assembled nodal force
    ``per_entry[k]`` ((M, 8, 3), e.g. from :meth:`Evaluator.fibre_force_per_excitation`)."""
    return element_force_matrix(model.mesh, model.fibre_entries.element, per_entry)


def internal_forces(model: FEModel, x: np.ndarray, device: str | None = None) -> np.ndarray:
    """(N, 3) internal forces ∂Π/∂x at positions x (N, 3) m; raises
    :class:`InvertedElementError` if an element is inverted."""
    f, _, jmin = Evaluator(model, device).forces(x)
    if np.any(jmin <= 0):
        raise InvertedElementError(f"{int(np.sum(jmin <= 0))} elements are inverted")
    return f


def tangent_stiffness(model: FEModel, x: np.ndarray, device: str | None = None) -> sp.csr_matrix:
    """(3N, 3N) tangent ∂²Π/∂x² at positions x (N, 3) m (no boundary conditions)."""
    return Evaluator(model, device).tangent(x)


def fibre_force_per_excitation(
    model: FEModel, x: np.ndarray, device: str | None = None
) -> np.ndarray:
    """(M, 8, 3) nodal force per unit excitation of each fibre entry at positions x; see
    :meth:`Evaluator.fibre_force_per_excitation` and :func:`fibre_force_matrix`."""
    return Evaluator(model, device).fibre_force_per_excitation(x)

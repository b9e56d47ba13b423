"""Fixed connectivity of a triangle mesh: midpoint subdivision matrix, vertex normals, a smoothing operator."""
from __future__ import annotations

import numpy as np

__all__ = ["MeshTopology"]


class MeshTopology:
    """A triangle mesh's fixed connectivity: midpoint subdivision matrix, per-vertex normals, a smoothing operator.

    Args:
        triangles: (F, 3) int triangles of the base mesh with V vertices.
        num_vertices: V.
        subdivide: number of midpoint subdivisions (0..2); the subdivided surface is the same surface.

    Attributes:
        S: scipy CSR (Vs, V) so that ``S @ base_vertices`` gives the subdivided vertices.
        faces: (Fs, 3) int32 subdivided triangles.

    Example:
        >>> topo = MeshTopology(fm.triangles, 3448, subdivide=1)
        >>> vs = topo.S @ fm.mean                              # (Vs, 3) subdivided vertices
        >>> vs.shape[0] > 3448
        True
    """

    def __init__(self, triangles: np.ndarray, num_vertices: int, subdivide: int = 1) -> None:
        import scipy.sparse as sp
        import trimesh

        tri = np.asarray(triangles, np.int64)
        self.base_faces = tri.astype(np.int32)
        self.num_base = int(num_vertices)
        S = sp.identity(self.num_base, format="csr", dtype=np.float64)
        faces = tri
        for _ in range(subdivide):
            n = S.shape[0]
            # subdivide a probe "mesh" whose coordinates are (id, id^2, 0): a new vertex is the midpoint of an
            # edge (a, b), so its coordinates (a+b)/2 and (a^2+b^2)/2 give a and b back (exact in float64)
            probe = np.zeros((n, 3))
            probe[:, 0] = np.arange(n)
            probe[:, 1] = np.arange(n, dtype=np.float64) ** 2
            pv, new_faces = trimesh.remesh.subdivide(probe, faces)
            mids = np.asarray(pv[n:], np.float64)
            s, q = 2 * mids[:, 0], 2 * mids[:, 1]
            disc = np.sqrt(np.maximum(2 * q - s * s, 0))
            a = np.rint((s - disc) / 2).astype(np.int64)
            b = np.rint((s + disc) / 2).astype(np.int64)
            rows = np.concatenate([np.arange(n), n + np.arange(len(mids)), n + np.arange(len(mids))])
            cols = np.concatenate([np.arange(n), a, b])
            vals = np.concatenate([np.ones(n), np.full(len(mids), 0.5), np.full(len(mids), 0.5)])
            M = sp.csr_matrix((vals, (rows, cols)), shape=(n + len(mids), n))
            S = M @ S
            faces = np.asarray(new_faces, np.int64)
        self.S = S.tocsr()
        self.faces = faces.astype(np.int32)
        nv = self.S.shape[0]
        self.num_vertices = nv
        self._inc_base = sp.csr_matrix(
            (np.ones(3 * len(tri)), (tri.reshape(-1), np.repeat(np.arange(len(tri)), 3))), shape=(self.num_base, len(tri)))
        # smoothing operator: average over the 1-ring including the vertex itself
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        A = sp.csr_matrix((np.ones(2 * len(e)), (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]]))),
                          shape=(nv, nv))
        A.data[:] = 1.0
        A = A + sp.identity(nv, format="csr")
        self.smooth = sp.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A
        self.smooth = self.smooth.tocsr()

    def subdivide_vertices(self, base: np.ndarray) -> np.ndarray:
        """(V, 3) base vertices -> (Vs, 3) subdivided vertices."""
        return np.asarray(self.S @ np.asarray(base, np.float64))

    def base_normals(self, base: np.ndarray) -> np.ndarray:
        """Area-weighted unit vertex normals of the base mesh, (V, 3) float64."""
        v = np.asarray(base, np.float64)
        t = self.base_faces
        fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        n = self._inc_base @ fn
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def normals(self, base: np.ndarray) -> np.ndarray:
        """Smooth unit normals on the subdivided vertices (interpolated base normals), (Vs, 3) float64."""
        n = self.S @ self.base_normals(base)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


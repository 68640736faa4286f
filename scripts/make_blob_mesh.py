"""Writes the mesh mpmtorch ships, mpmtorch/data/blob.ply: python3 scripts/make_blob_mesh.py [OUT.ply]

The blob is made by the project (mpmtorch.shapes.meshes.blob_mesh: an icosphere of 5,120 faces pushed out into a
round body with two ears and a snout, star-shaped so it stays closed), saved as binary PLY by trimesh (~98 KB). It is
the body or target of the 3D mesh experiments (experiment=sphere_to_blob3d) and of tests/test_shapes3d.py.
"""

from __future__ import annotations

import os
import sys

from mpmtorch.shapes.meshes import BLOB_MESH, blob_mesh

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_OUT = os.path.join(os.path.dirname(HERE), "mpmtorch", "data", BLOB_MESH)
MAX_BYTES = 100_000  # a shipped data file stays small


def main(out: str = DEFAULT_OUT) -> None:
    mesh = blob_mesh()
    if not mesh.is_watertight:
        raise SystemExit("make_blob_mesh: the blob came out not watertight; check blob_mesh")
    data = mesh.export(file_type="ply")
    if len(data) > MAX_BYTES:
        raise SystemExit(f"make_blob_mesh: {len(data)} bytes is over the {MAX_BYTES} a shipped file may take")
    with open(out, "wb") as f:
        f.write(data)
    print(f"{out}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, {len(data)} bytes, volume "
          f"{abs(mesh.volume):.4f} (bounding box side 1)")


if __name__ == "__main__":
    main(*sys.argv[1:])

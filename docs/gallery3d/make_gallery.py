"""Makes the pictures of docs/gallery3d: python docs/gallery3d/make_gallery.py (from the repository root).

A sphere, a torus (a genus-1 change of shape) and the shipped blob mesh, sampled at dx = 1/48 with 8 particles per
cell: three orthographic projected-density views (the 2D colour rule of the rest column density), the same as lit
points, and turntable GIFs.
"""

from __future__ import annotations

import os

from mpmtorch.pictures import render3d as r3
from mpmtorch.pictures.animation import write_gif
from mpmtorch.pictures.render import panel, save_png
from mpmtorch.shapes import meshes, solids

HERE = os.path.dirname(os.path.abspath(__file__))
DX = 1.0 / 48
CENTER, HALF = (0.5, 0.5, 0.5), 0.42


def main() -> None:
    bodies = {
        "sphere": solids.sphere(CENTER, 0.3),
        "torus": solids.torus(CENTER, 0.25, 0.1, axis="z"),  # a standing ring: the turntable shows it turn
        "blob": meshes.mesh_solid(meshes.data_path(meshes.BLOB_MESH), center=CENTER, size=0.6, voxel_res=96),
    }
    frame = dict(center=CENTER, half_width=HALF, pixels=200)
    fronts = []
    for name, solid in bodies.items():
        p = solids.sample_particles_3d(solid, DX, ppc=8)
        # One colour reference for every body: the rest density times the sphere's diameter.
        ref = r3.column_reference(float(p.mass[0] / p.vol[0]), 0.6)
        save_png(r3.render_views_3d(p.x, p.mass, dx=DX, reference_column_density=ref, **frame),
                 os.path.join(HERE, f"{name}_views_density.png"))
        save_png(r3.render_views_3d(p.x, p.mass, dx=DX, kind="points", **frame),
                 os.path.join(HERE, f"{name}_views_points.png"))
        lit = r3.turntable_frames(p.x, p.mass, dx=DX, frames=16, kind="points", **frame)
        write_gif(os.path.join(HERE, f"{name}_turntable.gif"), lit, fps=8)
        fronts += [r3.render_density_3d(p.x, p.mass, r3.turntable_view(30.0), dx=DX, reference_column_density=ref,
                                        **frame), lit[1]]
    labels = [f"{n} {k}" for n in bodies for k in ("density", "lit")]
    save_png(panel(fronts, labels), os.path.join(HERE, "sphere_torus_blob.png"))


if __name__ == "__main__":
    main()

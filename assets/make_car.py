"""Build assets/car.glb, the car drawn by the web app: `python assets/make_car.py`.

A 1:10 car with the BARC footprint (0.40 m x 0.20 m, wheelbase l_f + l_r = 0.25 m) in its body
frame: x forward, y to the left, z up, origin at the centre of mass on the ground. A dark
windshield and a yellow nose make the heading readable from above.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

LENGTH, WIDTH = 0.40, 0.20
"""Footprint (m), CarParams.length and CarParams.width."""
WHEELBASE = 0.25
"""l_f + l_r (m); the axles sit at x = +-WHEELBASE / 2."""
WHEEL_RADIUS, WHEEL_WIDTH = 0.035, 0.035
BODY_WIDTH = WIDTH - 2 * WHEEL_WIDTH - 0.01
"""The body sits between the wheels, so the wheels' outer faces span the footprint's width."""
OUT = Path(__file__).with_name("car.glb")


def _part(mesh: trimesh.Trimesh, rgba: tuple[int, int, int, int], metallic: float = 0.1,
          roughness: float = 0.6) -> trimesh.Trimesh:
    mesh.visual = trimesh.visual.TextureVisuals(
        material=trimesh.visual.material.PBRMaterial(
            baseColorFactor=rgba, metallicFactor=metallic, roughnessFactor=roughness
        )
    )
    return mesh


def _box(extents, centre) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def build() -> trimesh.Scene:
    """The car as a scene of coloured parts."""
    scene = trimesh.Scene()
    clearance = 0.025
    chassis_h = 0.045
    # Chassis: the full footprint length, between the wheels.
    scene.add_geometry(_part(_box((LENGTH, BODY_WIDTH, chassis_h), (0, 0, clearance + chassis_h / 2)),
                             (30, 110, 220, 255)), node_name="chassis")
    # Cabin, set back from the centre, with a sloped dark windshield in front of it.
    cabin_h = 0.045
    top = clearance + chassis_h
    scene.add_geometry(_part(_box((0.14, BODY_WIDTH * 0.8, cabin_h), (-0.05, 0, top + cabin_h / 2)),
                             (235, 240, 245, 255)), node_name="cabin")
    shield = trimesh.creation.box(extents=(0.012, BODY_WIDTH * 0.78, 0.06))
    tilt = trimesh.transformations.rotation_matrix(np.radians(-50), (0, 1, 0))
    shield.apply_transform(trimesh.transformations.translation_matrix((0.04, 0, top + 0.022)) @ tilt)
    scene.add_geometry(_part(shield, (25, 25, 35, 255), metallic=0.6, roughness=0.2), node_name="windshield")
    # Nose: a wedge (triangular prism) pointing forward, bright so the heading shows from above.
    half = BODY_WIDTH / 2
    x0, x1 = LENGTH / 2 - 0.09, LENGTH / 2
    z0, z1 = top, top + 0.03
    vertices = np.array([
        [x0, -half, z0], [x0, half, z0], [x1, half, z0], [x1, -half, z0],  # bottom
        [x0, -half, z1], [x0, half, z1],  # back edge, top
    ])
    faces = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 5], [0, 5, 4], [3, 4, 5], [3, 5, 2], [0, 4, 3], [1, 2, 5]])
    nose = trimesh.Trimesh(vertices, faces, process=True)
    nose.fix_normals()
    scene.add_geometry(_part(nose, (255, 200, 0, 255)), node_name="nose")
    # Rear wing, so the back also reads as the back.
    scene.add_geometry(_part(_box((0.03, BODY_WIDTH, 0.008), (-LENGTH / 2 + 0.02, 0, top + 0.05)),
                             (20, 20, 20, 255)), node_name="wing")
    for side in (-1, 1):
        scene.add_geometry(_part(_box((0.01, 0.01, 0.045), (-LENGTH / 2 + 0.02, side * half * 0.7, top + 0.024)),
                                 (20, 20, 20, 255)), node_name=f"wing_post_{'l' if side > 0 else 'r'}")
    # Four wheels on the axles; cylinders are built along z, so turn them onto the y axis.
    to_y = trimesh.transformations.rotation_matrix(np.pi / 2, (1, 0, 0))
    for ax, axle in ((WHEELBASE / 2, "front"), (-WHEELBASE / 2, "rear")):
        for side, name in ((1, "left"), (-1, "right")):
            wheel = trimesh.creation.cylinder(radius=WHEEL_RADIUS, height=WHEEL_WIDTH, sections=24)
            y = side * (WIDTH / 2 - WHEEL_WIDTH / 2)
            wheel.apply_transform(trimesh.transformations.translation_matrix((ax, y, WHEEL_RADIUS)) @ to_y)
            scene.add_geometry(_part(wheel, (25, 25, 25, 255), roughness=0.9), node_name=f"wheel_{axle}_{name}")
    return scene


def main() -> None:
    scene = build()
    lo, hi = scene.bounds
    assert np.allclose(hi[:2] - lo[:2], (LENGTH, WIDTH), atol=1e-6), (lo, hi)
    OUT.write_bytes(scene.export(file_type="glb"))
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes), bounds {np.round(lo, 3)} .. {np.round(hi, 3)}")


if __name__ == "__main__":
    main()

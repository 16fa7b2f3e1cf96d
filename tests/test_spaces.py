"""The odometry bench's street (sim/spaces.py): whatever the seed, the route the robot drives is
clear of parked cars (a car across the turn made seeds 1, 3, 4 and 5 drive through one)."""
import numpy as np

from arborsplat_ti.sim.scene import cast_rays, raycasting_scene
from arborsplat_ti.sim.spaces import street_mesh, street_route


def test_no_car_stands_on_the_street_route():
    route = street_route()
    x, y, heading = route.sample(np.arange(0.0, route.starts[-1], 0.25))
    left = np.column_stack([-np.sin(heading), np.cos(heading)])
    for seed in range(6):
        scene = raycasting_scene(street_mesh(np.random.default_rng([seed, 91])))
        # straight down from 3 m over the robot's footprint (centre line +- 0.8 m): the ground, no roof
        for side in (-0.8, 0.0, 0.8):
            xy = np.column_stack([x, y]) + side * left
            rays = np.column_stack([xy, np.full(len(xy), 3.0), np.zeros((len(xy), 2)), -np.ones(len(xy))])
            hits = cast_rays(scene, rays.astype(np.float32), threads=1)
            assert hits.hit.all()
            assert np.allclose(3.0 - hits.t, 0.0, atol=1e-4), f"seed {seed}: something stands on the route"

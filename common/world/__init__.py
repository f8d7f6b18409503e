"""The bevsplit world: a synthetic city rendered into a nuScenes dataroot.

The modules read as the making of a dataroot, one step each:

- :mod:`~common.world.rig`: the six cameras and the LIDAR_TOP frame (nuScenes' calibration);
- :mod:`~common.world.agents`: the ten detection classes (sizes, shapes, colours, motion);
- :mod:`~common.world.city`: the road network and the ego's and the agents' routes (pure numpy);
- :mod:`~common.world.scene`: one scene's tracks sampled at 2 Hz (pure numpy, seeded);
- :mod:`~common.world.render`: Panda3D's headless renderer (camera images and instance masks);
- :mod:`~common.world.visibility`: projected boxes, visible fractions and pixel counts;
- :mod:`~common.world.writer`: the nuScenes tables, JPEGs, map mask and CAN bus on disk;
- :mod:`~common.world.build`: all of it, scene by scene, in worker processes.

The world feeds :mod:`common.datasets.nuscenes`, which reads it like any nuScenes dataroot; the
nodes' cores never import it.
"""

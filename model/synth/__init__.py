"""The synthetic town (`vxp synth`): multi-traversal camera + LiDAR place data, ray cast on the CPU.

world.py (streets, blocks, buildings, furniture) -> materials.py (procedural albedo) -> scene.py (Open3D
RaycastingScene per run) -> camera.py / lidar.py (the two sensors) ; route.py (route and how each run drives it),
conditions.py (lighting, season, parked cars per run) ; town.py (the generator and presets), cli.py.
"""

"""The scene simulator and renderer shared by the seed scenarios: world, camera, lidar, costmap.

See /work/helpers/SCENE_API.md. Modules: `world` (Material, Box, Cylinder, Sphere, World), `robots`
(robot and feature models), `camera` (Camera, Render), `raycast` (the vectorised intersections),
`stereo` (StereoRig), `lidar` (lidar_scan), `costmap` (Costmap, local_costmap, costmap_at).
"""

"""The scene simulator and renderer shared by the seed scenarios: world, camera, lidar, costmap."""

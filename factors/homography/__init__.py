"""Planar-homography front-end (seed 002): marker tracks of two stationary cameras -> relative pose.

- camera.py:   MountedCamera (intrinsics, height, tilt), the marker plane's normal and distance
- detect.py:   MSER LED detection (single frame or LED on/off difference)
- tracks.py:   MarkerTrack and timestamp matching (Correspondences)
- estimate.py: RANSAC homography, cv2 decomposition chosen by the known normal, metric scale, planar
               refinement with covariance -> HomographyResult.observation() -> RelativePose;
               HomographyError("cannot estimate ...: reason") for degenerate input
- chain.py:    the paper's multi-step chaining of single steps (the graph is the fused alternative)
"""

"""Scenario definitions with ground truth for the seed front-ends (DMLS, homography, stereo)."""

"""Planar-homography front-end (seed 002): marker tracks of two stationary cameras -> relative pose."""

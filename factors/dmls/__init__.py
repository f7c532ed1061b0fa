"""DMLS front-end (seed 000): CNN box + 2D costmap region of search + handshake -> relative pose."""

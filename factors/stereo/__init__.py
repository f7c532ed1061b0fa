"""Model-based stereo front-end (seed 001): a supervisor localizes small robots -> relative positions."""

"""The seed papers' studies: simulated runs scored against their ground truth, each returning its
results as values (the `fleetloc report dmls|homography|stereo` commands format and write them).

They live under tools/ because a study composes every layer: it simulates data (datasets.scene,
datasets.scenarios), runs the front-ends (factors.dmls, .homography, .stereo) and fuses them in the
shared graph and the baselines (estimator). datasets/ keeps only the data generation, so the data
layer does not depend on the estimator it is used to test.
"""

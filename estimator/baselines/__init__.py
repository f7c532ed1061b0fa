"""fleetloc.estimator.baselines"""

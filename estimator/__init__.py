"""fleetloc.estimator"""

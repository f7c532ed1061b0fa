"""fleetloc.datasets"""

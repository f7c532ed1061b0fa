"""fleetloc.transports"""

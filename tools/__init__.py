"""fleetloc.tools"""

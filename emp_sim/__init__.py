"""The simulated fleet: SUMO drives traffic on a road network and writes raw fleet logs (Parquet), a
column mapping and a lanes GeoJSON, which `emp import logs` (emp_adapters.logs) reads like any fleet's.

sumo runs a simulation; networks builds or finds the road networks, demand draws the trips, pose turns
SUMO's front-bumper positions into body centres, lanes_geojson and mapping write the files beside the logs.
Only the CLI (`emp simulate`, `emp demo`) uses this package.
"""

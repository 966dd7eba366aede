"""Your fleet logs: any table of (log, time, object, position) rows, read through a TOML column mapping.

mapping (the TOML) -> read (find and read logs, unit conversions, row checks) -> resample -> scene;
lanes_geojson reads the optional lanes, geo projects lat/lon, check dry-runs a mapping, importer runs it.
"""

"""Writing LeRobotDatasets: whole episodes to the v3 files LeRobot reads, then optionally to the Hub.

`writer` writes the parquet data and metadata directly (stats from `fast_stats`, equal to LeRobot's) instead
of LeRobot's frame-by-frame path, which is too slow for replay buffers; `output` holds the output fields
both dataset CLIs share, `hub` the push and pull done the LeRobot way, and `staging` the hidden sibling
folders every output (datasets, buffers, caches) is written in and moved into place from.
"""

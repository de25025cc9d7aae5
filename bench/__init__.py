"""The benchmarks behind `tcsm bench`: the map, the store, the REST service, the zenoh bus and the
dashboard, measured on frames the simulator renders.

The top of the package graph: it may import every other tcsm package, and none imports it, so
what only the benchmarks need (psutil, playwright) stays out of the server.
"""

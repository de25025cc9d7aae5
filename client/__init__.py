"""Python client for a tcsm server (HTTP and zenoh) and a local replica of a map.

Empty until the zenoh/client issue lands; it exists so the distribution's layout is final.
"""

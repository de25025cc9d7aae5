"""The numba kernels of the semantic map, by owner; callers import the module they need.

- `pools`: the storage every kernel shares (voxel and block pools, hash tables, dictionary
  entries) and the probe-and-create of a voxel.
- `update`: the TCSM update, a frame's pixels or a voxel observation's rows.
- `observations`: a frame's voxel observation.
- `queries`: selections, labels and lookups of the pool; its rows exported and imported.
- `free_space`: free space (map setting `decay`): seen-through voxels, decay, removal.
- `log_rows`: the store's compact log rows.
- `block_payloads`: the serializer's block payloads.

numba caches a kernel under the stamp of its own file only, and the kernels of every module
inline the helpers of `pools`: after changing `pools.py` alone, delete the cached kernels
(`server/kernels/__pycache__`) or they keep the old helpers. (An install writes every file anew.)
"""

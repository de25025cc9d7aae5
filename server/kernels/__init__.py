"""The numba kernels of the semantic map, by owner; callers import the module they need.

- `pools`: the storage every kernel shares (voxel and block pools, hash tables, dictionary
  entries) and the probe-and-create of a voxel.
- `update`: the TCSM update, a frame's pixels or a voxel observation's rows.
- `observations`: a frame's voxel observation.
- `queries`: selections, labels and lookups of the pool; its rows exported and imported.
- `free_space`: free space (map setting `decay`): seen-through voxels, decay, removal.
- `log_rows`: the store's compact log rows.
- `block_payloads`: the serializer's block payloads.

numba checks a cached kernel against the stamp of its own file only, and every module here
inlines the helpers of `pools`: `pools` drops the package's cached kernels when its own source
changes (a digest beside them), so none keeps an old helper.
"""

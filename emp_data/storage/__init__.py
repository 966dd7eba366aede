"""The scenario store on disk, one idea per module.

- `codec`: the bytes of one zarr v3 sharded array: array metadata, shard index, chunk encode/decode
  with crc32c checksums. Every reader of shard files (the store reader, the SQL scans) goes through it.
- `files`: the store folder and the process's bounded pool of open shard files.
- `writer`: `StoreWriter`, its resumable parts and the commit into a zarr group.
- `reader`: `ScenarioStore`, with one batched scene reader and one batched range reader.

Names for stores (the registry) and datasets of several shard stores live in `emp_data.datasets`;
`emp_data.store` re-exports the public names of all of them.
"""

"""Pipeline stages, one module each (docs/pipeline.md, "Stages"; the list, what each takes and makes,
and what `--force` recomputes: `pipelines.registry`, and the README's stage table made from it).

Every stage is a pure function: an `ArtifactStore`, the input `ArtifactRef`s and a frozen config in,
one `ArtifactRef` out. Only these small references travel between Dask tasks; each stage reads its
inputs from the store and writes its outputs into it.
"""

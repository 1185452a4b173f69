"""Synthetic driving worlds written as real nuScenes and AV2 datasets, with rendered camera images.

- `world` (with `config`, `layout`, `roads`, `junctions`, `paths`, `elements`): the seeded road
  network as vector geometry;
- `route`: ego drives along lane successors with a speed profile;
- `paint`, `render`, `rig`: BEV paint of a vector map and ground-plane ray-cast camera images;
- `av2_writer`, `av2_render`: AV2 sensor log folders (a synthetic drive, or a real log with a map);
- `world_to_nuscenes` (+ the nuScenes writer `nuscenes_writer`): a nuScenes dataroot;
- `demo`: `write_demo_datasets(root, seed)`, the embedded demo data.
"""

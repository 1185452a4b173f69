"""Dataset extractors: nuScenes (nuscenes-devkit) and Argoverse 2 (av2), MapTracker's GT conventions.

`histrackmap.datasets.api` is the one entry point the pipeline uses: `list_scenes`, `extract_scene`.
"""

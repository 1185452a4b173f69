"""histrackmap: global vectorized HD maps from driving logs (HisTrackMap, ICCV 2025).

Sub-packages, one idea each:
  geometry   poses (SE(3) as 4x4 arrays), polyline resampling and rasterisation
  datasets   nuScenes and Argoverse 2 extractors (vector GT by MapTracker's conventions)
  synthetic  a seeded driving world written as real nuScenes / AV2 datasets
  tracking   the instance-level history-map tracker
  merge      tracked instances -> one global vector map per scene
  metrics    mAP, C-mAP, G-mAP
  model      the HisTrackMap network (PyTorch)
  viz        PNG renderings of global maps
"""

__version__ = "0.1.0"

"""City maps: one global vector map per location, fused from every scene that drove it.

  config    CityConfig: every knob of the fusion, one frozen record
  region    the area a scene drove (union of its frames' ROI boxes) and how often each place was driven
  distance  GlobalMapNet's two-way mean point-to-line distance between polylines
  splice    joining a scene's element into a city element: by projection, or weighted averaging
  fold      fold_scene(city, scene map, frames): one scene folded into the city map, with evidence
  table     the city_map table (data_specs.city_map) <-> the fold's in-memory state
  gt        the city's ground truth: every scene's GT tracks, one instance per map element
  tiles     sparse, tiled rasterisation on the G-mAP grid (bounded memory at city scale)
  metrics   city G-mAP and GAP, per location and by how many scenes drove an area
  gpkg      GeoPackage writer (sqlite3, no GDAL needed)
  wgs84     AV2 city frame -> WGS84 (av2's UTM conversion)
  globalmapnet_maps  GlobalMapNet's saved global maps read and scored like ours (was `city.replay`,
            which read as if it were the `replay` predictor; nothing here replays predictions)
"""

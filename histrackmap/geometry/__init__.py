"""Geometry: SE(3) poses as 4x4 arrays and vectorised polyline operations."""

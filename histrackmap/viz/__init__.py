"""Drawings of global maps: the PNG (cv2) with its G-mAP overlay, and the report page (report.html)
with each scene's map as compact JSON drawn as SVG in the browser."""

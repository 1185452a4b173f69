"""PNG renderings of global maps (cv2)."""

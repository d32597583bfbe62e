"""Pictures a person can check: bird's-eye views, camera overlays and contact sheets (OpenCV, PNG)."""

"""Transform estimation and its metrics: local-to-global registration (LGR), weighted Procrustes, RANSAC."""

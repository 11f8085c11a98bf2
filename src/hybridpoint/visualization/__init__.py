"""Pictures of registrations: PNG plots (no display needed), a self-contained HTML view, an Open3D viewer."""

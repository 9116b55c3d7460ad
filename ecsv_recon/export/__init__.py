"""Files for other tools: poses, COLMAP text model, nerfstudio transforms, meshes, report."""

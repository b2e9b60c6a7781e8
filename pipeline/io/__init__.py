"""Reading asset files and expanding inputs (trimesh, DracoPy, our tolerant OBJ/OFF readers)."""

"""Training loops (``vae``) and the utilities they share (``common``)."""

"""The embedded default model: generator (make_face.py) and the generated files."""

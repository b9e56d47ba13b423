"""facelight: estimate scene lighting from a face in a webcam image and light virtual objects with it."""
__version__ = "0.1.0"

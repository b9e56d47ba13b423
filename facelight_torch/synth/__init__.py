"""Synthetic faces: the Surrey Face Model, skin reflectance, the FaceMesh-to-SFM correspondence, the face renderer and recordings."""

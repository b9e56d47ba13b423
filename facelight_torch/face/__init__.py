"""Face: landmarks (FaceMesh), head tracking and pose, sample positions on the face, pixel sampling."""

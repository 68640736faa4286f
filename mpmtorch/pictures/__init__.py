"""Pictures: mass and point renderings (2D: render; 3D projected density, lit points and turntables: render3d),
animations, shape metrics."""

"""Pictures: mass and point renderings, animations, shape metrics."""

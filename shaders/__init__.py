"""Node-tree builders (volume and display materials) and the OSL bake camera."""

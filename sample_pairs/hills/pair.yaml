crs: EPSG:32633
dem_resolution: 1.0

crs: EPSG:32633
dem_resolution: 2.0

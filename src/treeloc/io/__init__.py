"""File formats: LAS/LAZ points, trajectory CSV, survey folders, the GeoPackage map, CSV exports."""

"""The bundled data: the synthetic forestry scene (with exact truth) and Middlebury's Motorcycle."""

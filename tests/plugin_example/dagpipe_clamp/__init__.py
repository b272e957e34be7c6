"""Example dagpipe plugin: its public modules are imported and their stages registered."""

"""The gevrm HDF5 dataset: schema, writer, reader, torch loader, and per-format ingesters."""

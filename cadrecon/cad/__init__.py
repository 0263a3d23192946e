"""CAD programs: DeepCAD's representation and I/O, the B-Rep kernel, synthetic programs,
constrained decoding."""

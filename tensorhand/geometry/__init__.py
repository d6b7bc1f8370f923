"""Pure geometry over tensors: camera model, rotations, rigid fits."""

"""Reading and writing the flexible arm's data: dataset folders and pose CSVs (:mod:`.dataset`),
video input (:mod:`.video`); SPEC section 5."""

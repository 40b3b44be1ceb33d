-- A scene submitted as a dataset reference stores that reference, not a copy of its window: the
-- reference is the scene's own row (`scenes.dataset_path`, the path below its dataset root;
-- `scene_index`; `start_frame`; the window's steps, history and future are the batch's
-- settings), and `window_sha256` is the SHA-256 (hex) of the window's prost encoding as it was
-- cut at submit. The coordinator cuts the window again when a lease needs it and refuses one
-- that hashes otherwise (the dataset changed under it). `scenario_pb` is NULL for those rows; a
-- window sent inline, or stored before this migration, keeps its bytes and no hash. A window of
-- the sample is about 250 kB: most of a database of many dataset windows was their copies.
ALTER TABLE scene_scenarios ADD COLUMN window_sha256 TEXT;

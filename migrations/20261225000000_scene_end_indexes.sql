-- Two indexes for what every scene's end asks inside the writer's transaction. Without them
-- each question read every scene of the batch, so a batch's completions cost writer time
-- quadratic in its scenes (3 ms a completion at 10 000 scenes, 74 ms at 100 000), and every
-- poll queued behind the writer waited as long.

-- Whether the batch has scenes left: its open (pending or running) scenes. Only open scenes
-- are in it: it shrinks as a batch runs and is empty once every batch has ended.
CREATE INDEX scenes_open ON scenes (batch_id) WHERE status IN ('pending', 'running');

-- Whether the scene whose augmentation job is inserted has a held-out twin in its batch (the
-- trigger augmentation_jobs_never_held_out): the held-out scenes by batch and scene index.
CREATE INDEX scenes_held_out ON scenes (batch_id, scene_index) WHERE holdout = 1;

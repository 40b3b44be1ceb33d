-- The scenes of a batch that are still open (pending or running). Every scene's end asks whether
-- its batch has any left, inside the writer's transaction; without this index the question
-- read every scene of the batch, so a batch's completions cost time quadratic in its scenes
-- (74 ms a completion at 100 000 scenes). Only open scenes are in it: it shrinks as a batch
-- runs and is empty once every batch has ended.
CREATE INDEX scenes_open ON scenes (batch_id) WHERE status IN ('pending', 'running');

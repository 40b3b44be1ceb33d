-- Worker identity bound to its registration: RegisterWorker returns a random secret and keeps
-- only its SHA-256 here (lower-case hex); every later call naming the worker must present the
-- secret. Rows registered before this column existed have NULL and must register again.
ALTER TABLE workers ADD COLUMN secret_sha256 TEXT;

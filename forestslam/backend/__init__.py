"""The back-end: which observations are one tree (:mod:`.association`), and the pose graph that makes
every stem one circle (:mod:`.graph`)."""

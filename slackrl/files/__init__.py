"""Run files on disk: their names and folders (:mod:`.artifacts`), how they are written (:mod:`.atomic`), the
shared ``--storage`` folder (:mod:`.shared_folder`) and whether a file's owning process lives (:mod:`.processes`).
No torch and no SQL: every layer above may use it."""

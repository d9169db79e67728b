"""Scene folders, their LMDBs and what the Data layer needs to read them back.

``scenes`` reads 7-Scenes and Cambridge Landmarks folders into frames (image + pose); ``labels``
turns a pose into the float vector stored in ``Datum.float_data``; ``lmdb_writer`` builds the LMDBs
and the mean image (``atomic``: build-then-rename folders, ``progress``: the stderr line);
``lmdb_reader`` reads Datums back; ``transform`` is Caffe's DataTransformer; ``prefetch`` the
background batch queue of the Data layer; ``fixtures`` writes tiny scene folders for tests.
"""

"""The Table 1 proxy and the study built on it: synthetic appearance along the real trajectories.

``render`` draws the synthetic room along a scene's real 7-Scenes trajectory and builds its LMDBs;
``study`` is the cells (scene x method x solver x seed), their order and the resumable ledger;
``train`` runs one cell; ``stats`` the Student-t intervals and paired t-tests over seeds;
``study_report`` the tables and the figure; ``paper_nets`` the GoogLeNet nets' cost for a GPU.
Import the module you need (``from posenet_euler.paper.proxy import study``): this package
re-exports nothing.
"""

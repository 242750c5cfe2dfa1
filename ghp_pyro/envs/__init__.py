"""The GHP-MDP task families as Gymnasium environments."""

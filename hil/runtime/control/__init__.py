"""Flight controllers behind one interface."""

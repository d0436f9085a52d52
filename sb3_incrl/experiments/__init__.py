"""The paper's experimental protocol, batch runs and figures."""

"""forcewatch: learn the force profile of contact-rich robot tasks and flag abnormal contact."""

__version__ = "0.1.0"

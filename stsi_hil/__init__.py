"""stsi-hil: controller and model for servo-hydraulic shake tables with table–structure
interaction (Xu 2022). The application layer; it talks to hardware only through
:mod:`drivers`."""

__version__ = "0.1.0"

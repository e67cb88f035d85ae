"""Ground-truth data sources: exact test motions at one grasp (:mod:`.probing`)."""

from .probing import grasp_contacts, probing_log, twist_jacobian

__all__ = ["grasp_contacts", "probing_log", "twist_jacobian"]

"""The diagnosis kernel (pure): consistency-based, minimal-cardinality."""

from .kernel import Conflict, Diagnosis, DiagnosisResult, Kernel, ObserverState, diagnose

__all__ = ["Conflict", "Diagnosis", "DiagnosisResult", "Kernel", "ObserverState", "diagnose"]

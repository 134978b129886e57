# Compiled modules or their sources: decided before any of them is imported (formation_sil_native).
import formation_sil_native

formation_sil_native.install()

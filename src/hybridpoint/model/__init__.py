"""The network: KPConv-FPN backbone, geometric transformer, dual-classes patch matching, patches, Sinkhorn,
and checkpoint loading (official HybridPoint / GeoTransformer containers and our safetensors)."""

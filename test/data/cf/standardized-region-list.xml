<?xml version="1.0"?>
<!-- Minimal CF standardized region list (map.nc uses no regions), for cfchecks -r offline. -->
<standard_region_list>
  <version_number>4</version_number>
  <date>2022-09-22</date>
  <entry id="global"/>
</standard_region_list>
